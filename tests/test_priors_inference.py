"""Priors at inference (issue 28): a user's prior files read per image, mapped to the model's input pixels, and
``vggt-ft infer --intrinsics / --poses / --depth`` writing what it used, in the priors' frame and unit."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from test_hostile_inputs import assert_one_line_error, exit_code
from vggt_ft.backbone import VGGTBackbone, load_and_preprocess_images
from vggt_ft.cameras import closed_form_inverse_se3, mat_to_quat
from vggt_ft.colmap.writer import Points3D, write_model
from vggt_ft.data import SyntheticScenes
from vggt_ft.data.colmap import ColmapCamera, ColmapImage
from vggt_ft.data.synthetic import SceneConfig
from vggt_ft.errors import InputError
from vggt_ft.export import export_task
from vggt_ft.tasks.priors import PriorsTask
from vggt_ft.tasks.priors.files import read_depth, read_intrinsics, read_poses
from vggt_ft.tasks.priors.inference import (apply_similarity, fit_similarity, load_prior_encoder, priors_batch)


def _scene(frames: int = 3, size: int = 112) -> dict:
    cfg = SceneConfig(num_frames=frames, height=size, width=size, num_objects=3, motion="static", num_tracks=0)
    return SyntheticScenes(1, cfg, seed=11)[0]


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _in_world(extrinsics: np.ndarray, R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    """Camera-from-world ``[S, 3, 4]`` of a world ``X_new = s R X + t``, camera coordinates scaled by ``s``."""
    rotation = extrinsics[:, :, :3] @ R.T
    translation = s * extrinsics[:, :, 3] - (rotation @ t[:, None])[..., 0]
    return np.concatenate([rotation, translation[..., None]], axis=-1)


# ---- the similarity -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("given", [("pose", "depth"), ("pose",), ("depth",), ()])
def test_fit_similarity_puts_exact_predictions_back_in_the_priors_frame_and_unit(given):
    scene = _scene(frames=4)
    E, depth = scene["extrinsics"].double().numpy(), scene["depth"].double()
    valid = scene["valid"].bool()
    # The user's world: the scene's, moved and in metres (x 2.5); the model's: the scene's as VGGT sees it.
    R_user, t_user, metres = _rotation(1), np.array([0.3, -1.0, 2.0]), 2.5
    E_user = _in_world(E, R_user, t_user, metres)
    R_model, t_model, units = _rotation(2), np.array([1.0, 0.5, -0.2]), 0.7
    E_model = _in_world(E, R_model, t_model, units)
    batch = {}
    if "pose" in given:
        batch.update(extrinsics=torch.from_numpy(E_user).float()[None], has_pose=torch.ones(1, 4, dtype=torch.bool))
    if "depth" in given:
        batch.update(prior_depth=(depth * metres).float()[None], prior_depth_valid=valid[None],
                     has_depth=torch.ones(1, 4, dtype=torch.bool))
    similarity = fit_similarity(torch.from_numpy(E_model), scene["intrinsics"], depth * units, batch)
    expected_unit = "metre" if "depth" in given else "poses" if "pose" in given else "normalised"
    assert similarity.unit == expected_unit
    assert similarity.frame == ("poses" if "pose" in given else "first camera")
    out_E, out_depth, _ = apply_similarity(similarity, torch.from_numpy(E_model), depth * units, torch.zeros(1, 3))
    # From poses alone the scale is the parallax search's (parallax_scale): exact depth maps, looked up bilinearly
    # where each one's points land in the others, give it to 1e-4.
    rtol = 1e-5 if "depth" in given else 2e-4
    if given:
        np.testing.assert_allclose(out_depth[valid].numpy(), (depth * metres)[valid].numpy(), rtol=rtol)
    if "pose" in given:
        np.testing.assert_allclose(out_E.numpy(), E_user, atol=1e-4 if "depth" in given else 1e-3)
    else:
        assert np.allclose(similarity.rotation, np.eye(3)) and np.allclose(similarity.translation, 0)


def test_the_scale_from_poses_comes_from_the_depth_maps_parallax_not_the_predicted_centres():
    """Poses alone, the predicted cameras all at one centre (a barely trained model's collapsed baselines: no fit of
    the centres can give a scale): from where the given poses put each frame's depth in the others, exact depth
    gives the scale to 1e-3, and each frame's depth off by its own factor (up to 5 %) moves it by 18 % (short
    baselines amplify depth errors; asserted: within 25 %). Given centres that do not stand apart (a camera
    turning on the spot: no parallax) give no scale, and the outputs stay normalised."""
    from vggt_ft.tasks.priors.inference import parallax_scale

    scene = _scene(frames=4)
    E, K, depth = scene["extrinsics"].double().numpy(), scene["intrinsics"], scene["depth"].double()
    units, metres = 0.7, 2.5
    E_user = torch.from_numpy(_in_world(E, _rotation(1), np.array([0.3, -1.0, 2.0]), metres))
    E_model = torch.from_numpy(E).clone()
    E_model[:, :, 3] = 0  # every predicted centre at the origin
    batch = {"extrinsics": E_user.float()[None], "has_pose": torch.ones(1, 4, dtype=torch.bool)}
    similarity = fit_similarity(E_model, K, depth * units, batch)
    assert similarity.unit == "poses" and similarity.scale == pytest.approx(units / metres, rel=1e-3)
    off = torch.tensor([1.0, 1.05, 0.96, 1.03], dtype=torch.float64)[:, None, None]
    assert parallax_scale(depth * units * off, K, E_user) == pytest.approx(units / metres, rel=0.25)
    spun = E_user.clone()
    spun[:, :, 3] = -(spun[:, :, :3] @ torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))  # one centre for all
    assert parallax_scale(depth * units, K, spun) is None
    assert fit_similarity(E_model, K, depth * units, {**batch, "extrinsics": spun.float()[None]}).unit == "normalised"


def test_points_and_cameras_move_together():
    scene = _scene()
    E = scene["extrinsics"].double()
    points = torch.randn(3, 5, 3, dtype=torch.float64)
    camera = (E[:, None, :, :3] @ points[..., None])[..., 0] + E[:, None, :, 3]
    batch = {"extrinsics": torch.from_numpy(_in_world(E.numpy(), _rotation(3), np.array([1.0, 2, 3]), 4.0)).float()[None],
             "has_pose": torch.ones(1, 3, dtype=torch.bool)}
    similarity = fit_similarity(E, scene["intrinsics"], torch.ones(3, 4, 4), batch)
    out_E, _, out_points = apply_similarity(similarity, E, torch.ones(3), points)
    moved = (out_E[:, None, :, :3] @ out_points[..., None])[..., 0] + out_E[:, None, :, 3]
    torch.testing.assert_close(moved * similarity.scale, camera)


# ---- the files ----------------------------------------------------------------------------------------------------
def _files(tmp_path: Path, n: int = 3) -> list[Path]:
    return [tmp_path / f"frame_{i:02d}.png" for i in range(n)]


def test_intrinsics_files_in_every_form_give_the_same_cameras(tmp_path):
    files = _files(tmp_path)
    K = [np.array([[100.0 + i, 0, 60], [0, 101.0 + i, 50], [0, 0, 1]]) for i in range(3)]
    (tmp_path / "list.json").write_text(json.dumps([k.tolist() for k in K]))
    (tmp_path / "named.json").write_text(json.dumps({"frame_00.png": K[0].tolist(), "frame_02": K[2].tolist()}))
    np.savetxt(tmp_path / "all.txt", np.concatenate(K))
    by_list = read_intrinsics(tmp_path / "list.json", files)
    by_text = read_intrinsics(tmp_path / "all.txt", files)
    named = read_intrinsics(tmp_path / "named.json", files)
    for i in range(3):
        assert np.array_equal(by_list[i].K, K[i]) and np.array_equal(by_text[i].K, K[i]) and by_list[i].model == 0
    assert sorted(named) == [0, 2] and np.array_equal(named[2].K, K[2])
    (tmp_path / "one.json").write_text(json.dumps({"K": K[1].tolist(), "model": "kannala_brandt",
                                                   "distortion": [0.1, 0.01, 0, 0]}))
    one = read_intrinsics(tmp_path / "one.json", files)
    assert sorted(one) == [0, 1, 2] and one[0].model == 1 and np.allclose(one[0].distortion, [0.1, 0.01, 0, 0])


def test_colmap_models_give_intrinsics_in_our_pixels_and_the_images_poses(tmp_path):
    files = _files(tmp_path, 2)
    E = _scene(frames=2)["extrinsics"].double().numpy()
    cameras = [ColmapCamera(1, "PINHOLE", 112, 112, np.array([90.0, 91.0, 56.0, 55.0])),
               ColmapCamera(2, "OPENCV_FISHEYE", 112, 112, np.array([40.0, 40.0, 56.0, 56.0, 0.1, 0.0, 0.0, 0.0]))]
    images = []
    for i, f in enumerate(files):
        xyzw = mat_to_quat(torch.from_numpy(E[i, :, :3])).numpy()
        images.append(ColmapImage(i + 1, np.array([xyzw[3], *xyzw[:3]]), E[i, :, 3], i + 1, f"sub/{f.name}",
                                  np.zeros((0, 2)), np.zeros(0, dtype=np.int64)))
    empty = Points3D(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), [])
    write_model(tmp_path / "sparse", cameras, images, empty)
    lenses, poses = read_intrinsics(tmp_path / "sparse", files), read_poses(tmp_path / "sparse", files)
    np.testing.assert_allclose(lenses[0].K, [[90, 0, 55.5], [0, 91, 54.5], [0, 0, 1]])  # COLMAP's centre at 0.5
    assert lenses[0].model == 0 and lenses[1].model == 1 and np.allclose(lenses[1].distortion, [0.1, 0, 0, 0])
    for i in range(2):
        np.testing.assert_allclose(poses[i], E[i], atol=1e-6)  # E is float32: its rotation is not exactly one


def test_tum_and_json_poses_are_camera_from_world(tmp_path):
    files = _files(tmp_path)
    E = _scene()["extrinsics"].double().numpy()
    world_from_camera = closed_form_inverse_se3(torch.from_numpy(E)).numpy()
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for f, P in zip(files, world_from_camera):
        q = mat_to_quat(torch.from_numpy(P[:3, :3])).numpy()
        lines.append(" ".join([f.stem, *map(repr, P[:3, 3].tolist()), *map(repr, q.tolist())]))
    (tmp_path / "tum.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "poses.json").write_text(json.dumps({f.name: e.tolist() for f, e in zip(files[1:], E[1:])}))
    tum, named = read_poses(tmp_path / "tum.txt", files), read_poses(tmp_path / "poses.json", files)
    for i in range(3):
        np.testing.assert_allclose(tum[i], E[i], atol=1e-6)
    assert sorted(named) == [1, 2] and np.allclose(named[1], E[1])


def test_depth_files_by_stem_in_their_unit(tmp_path):
    files = _files(tmp_path)
    depth = np.random.default_rng(0).uniform(0.5, 4.0, size=(30, 40)).astype(np.float32)
    (tmp_path / "depth").mkdir()
    np.save(tmp_path / "depth" / "frame_00.npy", depth)
    cv2.imwrite(str(tmp_path / "depth" / "frame_01.png"), np.round(depth * 1000).astype(np.uint16))
    with pytest.raises(Exception, match="--depth-scale"):
        read_depth(tmp_path / "depth", files)
    out = read_depth(tmp_path / "depth", files, depth_scale=0.001)
    assert sorted(out) == [0, 1], "a frame without a file has no depth prior"
    np.testing.assert_allclose(out[1], np.round(depth * 1000) / 1000, rtol=1e-6)
    np.testing.assert_allclose(out[0], depth * 0.001, rtol=1e-6)  # the scale applies to .npy too


def test_priors_batch_maps_a_photos_priors_to_the_input_pixels(tmp_path):
    # A 224 x 168 photo, cropped to 112 wide: input pixel centres land on photo pixels (2 x, 0.5 px offset).
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((168, 224, 3), np.uint8))
    images, files, maps = load_and_preprocess_images([tmp_path / "a.png"], target_size=112, return_maps=True)
    H, W = images.shape[-2:]
    K = np.array([[200.0, 0, 111.5], [0, 200.0, 83.5], [0, 0, 1]])
    y, x = np.mgrid[0:84, 0:112]  # a depth map at half the photo's resolution: depth = 1 + its column / 10
    depth = (1 + x / 10).astype(np.float32)
    from vggt_ft.tasks.priors.files import Lens

    batch = priors_batch(files, maps, (H, W), {0: Lens(0, K, np.zeros(4))}, None, {0: depth}, depth_density=1.0)
    K_in = batch["intrinsics"][0, 0].double().numpy()
    # The same ray: input pixel (u, v) is photo pixel ((u - ox) / sx, (v - oy) / sy).
    m = maps[0]
    u, v = 30.0, 17.0
    photo = np.array([(u - m.offset_x) / m.scale_x, (v - m.offset_y) / m.scale_y, 1])
    ray_in = np.linalg.solve(K_in, [u, v, 1])
    np.testing.assert_allclose(ray_in, np.linalg.solve(K, photo), atol=1e-6)
    # Depth at the input's pixel centres: the nearest depth pixel of the same photo point.
    xp = (np.arange(W) - m.offset_x) / m.scale_x
    expected = 1 + np.rint((xp + 0.5) * 112 / 224 - 0.5) / 10
    np.testing.assert_allclose(batch["prior_depth"][0, 0].numpy(), np.broadcast_to(expected, (H, W)), rtol=1e-6)
    assert batch["prior_depth_valid"].all() and batch["has_depth"].all() and batch["has_intrinsics"].all()


# ---- the command --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """A priors checkpoint's export whose adapters are not zero (as after training), VGGT the shipped weights."""
    torch.manual_seed(0)
    task = PriorsTask(VGGTBackbone("tiny", weights="tiny-synthetic", heads=["camera", "depth", "point"],
                                   verbose=False))
    with torch.no_grad():
        for name, p in task.prior_encoder.named_parameters():
            if ".out." in name or name.startswith("pose.2."):
                p.normal_(0, 0.02)
    out = tmp_path_factory.mktemp("export") / "vggt-priors.safetensors"
    export_task(task, out)
    return out


def _photos(tmp_path: Path, scene: dict) -> tuple[Path, list[Path]]:
    folder = tmp_path / "photos"
    folder.mkdir()
    files = []
    for i, image in enumerate(scene["images"]):
        files.append(folder / f"frame_{i:02d}.png")
        cv2.imwrite(str(files[-1]), cv2.cvtColor((image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8),
                                                 cv2.COLOR_RGB2BGR))
    return folder, files


def _write_priors(tmp_path: Path, name: str, files: list[Path], scene: dict, E_user: np.ndarray, metres: float,
                  intrinsics_for: list[int]) -> list[str]:
    root = tmp_path / name
    (root / "depth").mkdir(parents=True)
    (root / "K.json").write_text(json.dumps({files[i].name: scene["intrinsics"][i].double().tolist()
                                             for i in intrinsics_for}))
    (root / "poses.json").write_text(json.dumps({f.name: e.tolist() for f, e in zip(files, E_user)}))
    for f, d, v in zip(files, scene["depth"].numpy(), scene["valid"].numpy()):
        np.save(root / "depth" / f"{f.stem}.npy", np.where(v, d * metres, 0).astype(np.float32))
    return ["--intrinsics", str(root / "K.json"), "--poses", str(root / "poses.json"), "--depth", str(root / "depth")]


def test_infer_with_priors_records_them_and_answers_in_their_frame_and_unit(exported, tmp_path):
    scene = _scene()
    folder, files = _photos(tmp_path, scene)
    E = scene["extrinsics"].double().numpy()
    metres = 2.5
    E_a = _in_world(E, _rotation(4), np.array([0.5, 0.0, -1.0]), metres)
    common = ["infer", str(folder), "--weights", str(exported), "--size", "112", "--no-ply", "--no-glb", "--no-maps",
              "--no-cameras"]
    out_a = tmp_path / "a.npz"
    assert exit_code([*common, "--out", str(out_a), *_write_priors(tmp_path, "a", files, scene, E_a, metres, [0, 2])]) == 0
    a = np.load(out_a)
    assert a["priors_given"].tolist() == [[True, True, True], [False, True, True], [True, True, True]]
    assert list(a["prior_names"]) == ["intrinsics", "pose", "depth"]
    np.testing.assert_allclose(a["prior_intrinsics"][[0, 2]], scene["intrinsics"][[0, 2]].numpy(), rtol=1e-6)
    # Depth at the density the encoder was trained at (1 %), on the pixels evaluation uses.
    assert (0.004 < a["prior_depth_pixels"] / (112 * 112)).all() and (a["prior_depth_pixels"] / (112 * 112) < 0.02).all()
    assert str(a["depth_unit"]) == str(a["translation_unit"]) == "metre" and str(a["world_frame"]) == "poses"
    # The scale: predicted depth matches the given depth (in metres) in the median over the given pixels.
    given = scene["depth"].numpy() * metres
    ratio = a["depth"][..., 0][scene["valid"].numpy()] / given[scene["valid"].numpy()]
    assert 0.7 < float(np.median(ratio)) < 1.4

    # The same priors in another world frame: the same depth, and the cameras moved by that frame's change.
    R_b, t_b = _rotation(5), np.array([-2.0, 1.0, 3.0])
    E_b = _in_world(E_a, R_b, t_b, 1.0)
    out_b = tmp_path / "b.npz"
    assert exit_code([*common, "--out", str(out_b), *_write_priors(tmp_path, "b", files, scene, E_b, metres, [0, 2])]) == 0
    b = np.load(out_b)
    np.testing.assert_allclose(b["depth"], a["depth"], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(b["extrinsics"], _in_world(a["extrinsics"].astype(np.float64), R_b, t_b, 1.0),
                               atol=2e-3)

    # Without priors the same weights answer in VGGT's frame, and say so.
    out_c = tmp_path / "c.npz"
    assert exit_code([*common, "--out", str(out_c)]) == 0
    c = np.load(out_c)
    assert str(c["depth_unit"]) == "normalised" and str(c["world_frame"]) == "first camera"
    assert "priors_given" not in c
    assert np.array_equal(c["similarity"], np.eye(4))


def test_the_exported_encoder_is_read_back_as_trained(exported):
    from vggt_ft.backbone.config import VGGTConfig

    config = VGGTConfig.resolve("tiny")
    encoder, density = load_prior_encoder(exported.with_name(exported.stem + ".task.safetensors"), config.embed_dim,
                                          config.patch_size)
    assert encoder.priors == ("intrinsics", "pose", "depth") and density == 0.01
    assert any(p.abs().sum() > 0 for n, p in encoder.named_parameters() if ".out." in n)


@pytest.mark.parametrize("density", ["nan", "0", "2", "many"])
def test_an_encoder_files_metadata_is_checked_as_data(density, exported, tmp_path):
    from safetensors.torch import load_file, save_file

    source = exported.with_name(exported.stem + ".task.safetensors")
    bad = tmp_path / "bad.task.safetensors"
    save_file(load_file(str(source)), str(bad), {"task": "PriorsTask", "priors": "intrinsics,pose,depth",
                                                 "depth_density": density})
    from vggt_ft.backbone.config import VGGTConfig
    from vggt_ft.errors import InputError

    config = VGGTConfig.resolve("tiny")
    with pytest.raises(InputError, match=str(bad)):
        load_prior_encoder(bad, config.embed_dim, config.patch_size)


@pytest.mark.parametrize("case, needle", [
    ("unknown image", "name no image"),
    ("bad matrix", "expected [3, 3]"),
    ("png without scale", "--depth-scale"),
    ("no encoder", "task.safetensors"),
    ("two scenes", "one scene"),
    ("not priors", "not 'PriorsTask'"),
])
def test_bad_prior_inputs_are_one_line_errors_before_the_model(case, needle, exported, tmp_path, capsys):
    scene = _scene(frames=2)
    folder, files = _photos(tmp_path, scene)
    weights = str(exported)
    extra: list[str] = []
    inputs, out = [str(folder)], ["--out", str(tmp_path / "o.npz")]
    if case == "unknown image":
        (tmp_path / "K.json").write_text(json.dumps({"nope.png": np.eye(3).tolist()}))
        extra = ["--intrinsics", str(tmp_path / "K.json")]
    elif case == "bad matrix":
        (tmp_path / "K.json").write_text(json.dumps({files[0].name: [[1, 0], [0, 1]]}))
        extra = ["--intrinsics", str(tmp_path / "K.json")]
    elif case == "png without scale":
        (tmp_path / "d").mkdir()
        cv2.imwrite(str(tmp_path / "d" / f"{files[0].stem}.png"), np.full((112, 112), 1000, np.uint16))
        extra = ["--depth", str(tmp_path / "d")]
    elif case == "no encoder":
        lone = tmp_path / "lone.safetensors"
        lone.write_bytes(exported.read_bytes())
        (tmp_path / "lone.config.json").write_text(exported.with_name(exported.stem + ".config.json").read_text())
        weights = str(lone)
        (tmp_path / "K.json").write_text(json.dumps(np.eye(3).tolist()))
        extra = ["--intrinsics", str(tmp_path / "K.json")]
    elif case == "two scenes":
        second = tmp_path / "second"
        second.mkdir()
        for f in files:
            (second / f.name).write_bytes(f.read_bytes())
        (tmp_path / "K.json").write_text(json.dumps(np.eye(3).tolist()))
        extra, out = ["--intrinsics", str(tmp_path / "K.json")], ["--out", str(tmp_path / "many")]
        inputs.append(str(second))
    elif case == "not priors":
        from safetensors.torch import save_file

        save_file({"head.weight": torch.zeros(1)}, str(tmp_path / "other.safetensors"), {"task": "NVSTask"})
        (tmp_path / "K.json").write_text(json.dumps(np.eye(3).tolist()))
        extra = ["--intrinsics", str(tmp_path / "K.json"), "--prior-encoder", str(tmp_path / "other.safetensors")]
    code = exit_code(["infer", *inputs, "--weights", weights, "--size", "112", *out, *extra])
    assert code != 0
    assert_one_line_error(capsys.readouterr().err, needle)
    assert not (tmp_path / "o.npz").exists()


def test_predict_priors_on_photo_folders_says_what_is_missing_and_where_to_give_it(tmp_path, capsys):
    from test_hostile_inputs import tiny_fit

    ckpt = tiny_fit(tmp_path, "priors", "fit")
    folder, _ = _photos(tmp_path, _scene(frames=2))
    argv = ["predict", "priors", f"--ckpt_path={ckpt}", f"--trainer.default_root_dir={tmp_path / 'predict'}",
            "--data.init_args.predict=vggt_ft.data.ImageFolders", f"--data.init_args.predict.init_args.folders=[{folder}]",
            "--data.init_args.predict.init_args.size=112", "--trainer.enable_progress_bar=false"]
    capsys.readouterr()
    assert exit_code(argv) != 0
    assert_one_line_error(capsys.readouterr().err, "intrinsics", "eval_priors=[]", "vggt-ft infer --intrinsics")
    assert not list((tmp_path / "predict").rglob("*.npz"))
    # Without priors the recipe's writer writes the predictions, as the geometry recipe's does.
    assert exit_code([*argv, "--model.init_args.eval_priors=[]"]) == 0
    assert [p.name for p in (tmp_path / "predict" / "predictions").glob("*.npz")] == [f"{folder.name}.npz"]


def test_predict_priors_on_photo_folders_with_their_intrinsics_gives_what_infer_gives(tmp_path):
    """ImageFolders' ``intrinsics``: the cameras of a folder's photos reach the priors task's predict step as
    `vggt-ft infer --intrinsics` gives them to the same weights (the same depth and cameras), and change the
    prediction against none; a file without a camera for every photo is one line naming it, before the model."""
    from test_hostile_inputs import tiny_fit

    ckpt = tiny_fit(tmp_path, "priors", "fit")
    scene = _scene(frames=2)
    folder, files = _photos(tmp_path, scene)
    cameras = tmp_path / "K.json"
    cameras.write_text(json.dumps({f.name: k.double().tolist() for f, k in zip(files, scene["intrinsics"])}))
    base = ["predict", "priors", f"--ckpt_path={ckpt}", "--data.init_args.predict=vggt_ft.data.ImageFolders",
            f"--data.init_args.predict.init_args.folders=[{folder}]", "--data.init_args.predict.init_args.size=112",
            "--trainer.enable_progress_bar=false"]
    runs = {}
    for name, flags in (("given", [f"--data.init_args.predict.init_args.intrinsics={cameras}",
                                   "--model.init_args.eval_priors=[intrinsics]"]),
                        ("none", ["--model.init_args.eval_priors=[]"])):
        assert exit_code([*base, f"--trainer.default_root_dir={tmp_path / name}", *flags]) == 0
        runs[name] = np.load(tmp_path / name / "predictions" / f"{folder.name}.npz")
    exported = tmp_path / "priors.safetensors"
    assert exit_code(["export", str(ckpt), "--out", str(exported)]) == 0
    assert exit_code(["infer", str(folder), "--weights", str(exported), "--size", "112", "--intrinsics", str(cameras),
                      "--out", str(tmp_path / "infer.npz"), "--no-ply", "--no-glb", "--no-maps", "--no-cameras"]) == 0
    inferred = np.load(tmp_path / "infer.npz")
    np.testing.assert_allclose(runs["given"]["depth"], inferred["depth"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(runs["given"]["extrinsics"], inferred["extrinsics"], atol=1e-4)
    assert not np.array_equal(runs["given"]["depth"], runs["none"]["depth"])
    # One photo without a camera: refused when the dataset is built, naming the file and the photo.
    cameras.write_text(json.dumps({files[0].name: scene["intrinsics"][0].double().tolist()}))
    from vggt_ft.data import ImageFolders

    with pytest.raises(InputError, match=rf"K\.json: no camera for 1 of the 2 images .*{files[1].name}"):
        ImageFolders(folders=[str(folder)], size=112, intrinsics=str(cameras))
