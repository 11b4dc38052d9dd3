"""Reading VGGT checkpoints: local ``.safetensors`` / ``.pt`` / ``.pth`` files or Hugging Face Hub repos.

Checkpoints that do not fit the model are errors that list every missing, unexpected and mis-shaped key;
stored dtypes (float16, bfloat16, float32) are cast to the model's on load.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from vggt_ft.errors import InputError

WEIGHT_FILES = ("model.safetensors", "model.pt", "model.pth")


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
    """A local file, a folder holding one of :data:`WEIGHT_FILES`, or a Hub repo id such as ``facebook/VGGT-1B``."""
    path = Path(source).expanduser()
    if path.is_file():
        return path
    if path.is_dir():
        for name in WEIGHT_FILES:
            if (path / name).is_file():
                return path / name
        raise FileNotFoundError(f"{path} holds none of {list(WEIGHT_FILES)}")
    text = str(source)
    if path.suffix in (".safetensors", ".pt", ".pth") or text.startswith((".", "/", "~")) or text.count("/") != 1:
        raise FileNotFoundError(f"checkpoint not found: {source} (neither a local file nor a Hub repo id 'owner/name')")
    return _download_from_hub(text)


def _download_from_hub(repo_id: str) -> Path:
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import EntryNotFoundError, LocalEntryNotFoundError, RepositoryNotFoundError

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


def _offline_error(repo_id: str, name: str, err: Exception) -> FileNotFoundError:
    return FileNotFoundError(
        f"could not fetch '{name}' of '{repo_id}' from the Hugging Face Hub ({type(err).__name__}: {err}).\n"
        f"Download https://huggingface.co/{repo_id}/resolve/main/{name} on a machine with internet access and "
        f"pass its local path instead of '{repo_id}' (e.g. VGGT.from_pretrained('/data/{repo_id.split('/')[-1]}/"
        f"{name}')), or fill the Hub cache with `hf download {repo_id} {name}` (huggingface_hub's command)."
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
