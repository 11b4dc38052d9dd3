"""Reading VGGT checkpoints: local ``.safetensors`` / ``.pt`` / ``.pth`` files, Hugging Face Hub repos, or the
weights shipped inside the package (:func:`shipped_weights`, e.g. ``tiny-synthetic``).

Checkpoints that do not fit the model are errors that list every missing, unexpected and mis-shaped key;
stored dtypes (float16, bfloat16, float32) are cast to the model's on load. A weights file may carry its
architecture beside it, as ``vggt-ft export`` writes it (``<stem>.config.json``, :func:`weights_config`).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import Tensor, nn

from vggt_ft.errors import InputError

WEIGHT_FILES = ("model.safetensors", "model.pt", "model.pth")
#: weights that ship inside the package, ``<name>.safetensors`` + ``<name>.config.json`` + ``<name>.card.json``
#: (how it was trained, its metrics: ``tools/make_tiny_synthetic.py``).
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"


def shipped_weights() -> list[str]:
    """Names of the weights inside the package (``tiny-synthetic``: the tiny VGGT trained on synthetic scenes)."""
    return sorted(p.name.removesuffix(".safetensors") for p in PRETRAINED_DIR.glob("*.safetensors"))


def config_path_beside(weights: str | Path) -> Path:
    """``<stem>.config.json`` beside a weights file: the architecture ``vggt-ft export`` writes there."""
    weights = Path(weights)
    return weights.with_name(weights.name.removesuffix(weights.suffix) + ".config.json")


def weights_config(path: str | Path) -> Path | None:
    """The architecture file that came with the weights file ``path``, or ``None`` when it has none."""
    config = config_path_beside(path)
    return config if Path(path).is_file() and config.is_file() else None


class CheckpointMismatchError(InputError):
    """A state dict whose keys or shapes do not fit the model."""


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """Tensors of a ``.safetensors`` file, or of a torch file (loaded with ``weights_only=True``).

    Torch files may wrap the state dict as ``{"model": ...}`` or ``{"state_dict": ...}`` (training checkpoints).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file not found: {path}")
    if path.suffix == ".safetensors":
        return _read_safetensors(path)
    if path.suffix not in (".pt", ".pth", ".bin", ".ckpt"):
        raise ValueError(f"{path}: unsupported checkpoint format {path.suffix!r}; use .safetensors, .pt or .pth")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - pickle errors carry no file name
        text = str(err).strip().splitlines()
        raise ValueError(f"{path}: cannot be read as a torch checkpoint with weights_only=True (truncated, corrupt "
                         f"or holding code?): {text[0] if text else type(err).__name__}") from None
    for key in ("model", "state_dict"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(v, Tensor) for v in obj.values()):
        raise ValueError(f"{path}: expected a dict of tensors (a state dict), got {type(obj).__name__}")
    return obj


def _read_safetensors(path: Path) -> dict[str, Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    size = path.stat().st_size
    if size < 8:
        raise ValueError(f"{path}: {size} bytes, not a safetensors file (it needs at least an 8-byte header length): "
                         "an empty or truncated download?")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise ValueError(f"{path}: truncated or not a safetensors file ({size} bytes): {err}") from None


def resolve_weights(source: str | Path) -> Path:
    """A local file, a folder holding one of :data:`WEIGHT_FILES`, the name of weights the package ships
    (:func:`shipped_weights`; a file or folder of that name here comes first), or a Hub repo id such as
    ``facebook/VGGT-1B``."""
    path = Path(source).expanduser()
    if path.is_file():
        return path
    if not path.is_dir() and str(source) in shipped_weights():
        return PRETRAINED_DIR / f"{source}.safetensors"
    if path.is_dir():
        for name in WEIGHT_FILES:
            if (path / name).is_file():
                return path / name
        shadowed = (f" (this folder here hides the shipped weights {source!r}: run elsewhere or rename it)"
                    if str(source) in shipped_weights() else "")
        raise FileNotFoundError(f"{path} holds none of {list(WEIGHT_FILES)}{shadowed}")
    text = str(source)
    if path.suffix in (".safetensors", ".pt", ".pth") or text.startswith((".", "/", "~")) or text.count("/") != 1:
        raise FileNotFoundError(f"checkpoint not found: {source} (neither a local file, nor weights the package ships "
                                f"({', '.join(shipped_weights()) or 'none'}), nor a Hub repo id 'owner/name')")
    return _download_from_hub(text)


def _hub_unreachable(timeout: float = 3.0) -> str | None:
    """Why the Hub cannot be reached from here (``None``: it may be). huggingface_hub retries a failed connection
    five times with back-off (23 s) before it says so; one TCP connect tells first. Behind a proxy (``HTTPS_PROXY``)
    the direct connect proves nothing, so nothing is probed."""
    import socket
    from urllib.parse import urlparse

    from huggingface_hub import constants

    if constants.HF_HUB_OFFLINE:
        return "HF_HUB_OFFLINE is set"
    if any(os.environ.get(k) for k in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy")):
        return None
    url = urlparse(constants.ENDPOINT)
    try:
        socket.create_connection((url.hostname, url.port or (443 if url.scheme == "https" else 80)), timeout).close()
    except OSError as err:
        return f"{url.hostname} cannot be reached: {err}"
    return None


def _download_from_hub(repo_id: str) -> Path:
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import EntryNotFoundError, LocalEntryNotFoundError, RepositoryNotFoundError

    for name in WEIGHT_FILES[:2]:  # a copy in the Hub cache needs no network
        try:
            return Path(hf_hub_download(repo_id, name, local_files_only=True))
        except (LocalEntryNotFoundError, EntryNotFoundError):
            pass
    offline = _hub_unreachable()
    if offline is not None:
        raise _offline_error(repo_id, WEIGHT_FILES[0], offline)
    last_err: Exception | None = None
    for name in WEIGHT_FILES[:2]:
        try:
            return Path(hf_hub_download(repo_id, name))
        except LocalEntryNotFoundError as err:  # offline and not cached (a subclass of EntryNotFoundError)
            raise _offline_error(repo_id, name, err) from err
        except (EntryNotFoundError, RepositoryNotFoundError) as err:
            last_err = err
        except Exception as err:  # proxy, TLS or HTTP errors: explain how to get the file by hand
            raise _offline_error(repo_id, name, err) from err
    raise FileNotFoundError(f"Hub repo '{repo_id}' has none of {list(WEIGHT_FILES[:2])}: {last_err}")


def _offline_error(repo_id: str, name: str, err: Exception | str) -> FileNotFoundError:
    why = err if isinstance(err, str) else f"{type(err).__name__}: {err}"
    return FileNotFoundError(
        f"could not fetch '{name}' of '{repo_id}' from the Hugging Face Hub ({why}), and the Hub cache holds no "
        f"copy. Download https://huggingface.co/{repo_id}/resolve/main/{name} on a machine with internet access and "
        f"pass its local path instead of '{repo_id}' (`--weights /data/{repo_id.split('/')[-1]}/{name}`, "
        f"`weights: PATH` in a recipe, VGGT.from_pretrained(PATH)), or fill the Hub cache with "
        f"`hf download {repo_id} {name}` (huggingface_hub's command)."
    )


def mismatch_report(expected: dict[str, Tensor], state_dict: dict[str, Tensor], source: str) -> str:
    """Every missing, unexpected and mis-shaped key of ``state_dict`` against ``expected`` ("" when it fits)."""
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    mis_shaped = sorted(f"{k}: checkpoint {tuple(state_dict[k].shape)} vs model {tuple(expected[k].shape)}"
                        for k in set(expected) & set(state_dict)
                        if getattr(state_dict[k], "shape", None) != expected[k].shape)
    if not (missing or unexpected or mis_shaped):
        return ""
    lines = [f"{source} does not fit the model:"]
    for title, items in (("missing keys", missing), ("unexpected keys", unexpected), ("wrong shapes", mis_shaped)):
        if items:
            shown = ", ".join(items[:20]) + (f", ... ({len(items) - 20} more)" if len(items) > 20 else "")
            lines.append(f"  {len(items)} {title}: {shown}")
    return "\n".join(lines)


def load_into(model: nn.Module, state_dict: dict[str, Tensor], *, source: str = "checkpoint",
              assign: bool = False, device: str | torch.device | None = None) -> None:
    """Strictly load ``state_dict`` into ``model``, casting floating tensors to the dtype of the model's own.

    ``assign=True`` (for meta-device models) replaces the model's tensors with copies of the checkpoint's, on
    ``device`` (default: the model tensor's, the CPU for meta ones), made one at a time: safetensors tensors are
    views of the memory-mapped file, and kept as parameters they would stay page-cache pages the kernel may drop
    and read back while the model runs (measured: a VGGT-1B forward 1.2-1.3x slower than on copies), with one
    kept view holding the whole file mapped.
    """
    expected = model.state_dict()
    report = mismatch_report(expected, state_dict, source)
    if report:
        raise CheckpointMismatchError(report)
    cast = {}
    for k, v in state_dict.items():
        ref = expected[k]
        dtype = ref.dtype if v.is_floating_point() and ref.is_floating_point() else v.dtype
        if assign:
            cast[k] = v.to(device or ("cpu" if ref.is_meta else ref.device), dtype, copy=True)
        else:
            cast[k] = v.to(ref.device, dtype)
    model.load_state_dict(cast, strict=True, assign=assign)


def config_for_weights(config, weights_path: str | Path | None):
    """The :class:`~vggt_ft.backbone.config.VGGTConfig` to build for ``weights_path``.

    ``config=None``: the architecture file beside the weights (:func:`weights_config`), else VGGT-1B. A config
    given as well must be that architecture: weights trained with one architecture never load into another
    silently (a field that changes no shape, such as ``rope_freq``, would).
    """
    from .config import VGGTConfig

    beside = weights_config(weights_path) if weights_path is not None else None
    if beside is None:
        return VGGTConfig.resolve(config)
    recorded = VGGTConfig.from_file(beside)
    if config is None:
        return recorded
    chosen = VGGTConfig.resolve(config)
    if chosen != recorded:
        ours, theirs = chosen.to_dict(), recorded.to_dict()
        fields = ", ".join(f"{k} {ours[k]!r} vs {theirs[k]!r}" for k in ours if ours[k] != theirs[k])
        raise InputError(f"the weights {weights_path} were trained with the architecture in {beside}, and the config "
                         f"{config!r} differs ({fields}): leave the config out, or give that file")
    return chosen
