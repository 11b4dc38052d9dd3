"""Tests for vggt_ft.cameras."""

import math

import pytest
import torch

from vggt_ft import cameras as geo


def random_rotations(n: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """Rotation matrices [n, 3, 3] from the QR of Gaussian matrices, flipped to det +1."""
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=generator, dtype=dtype))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[..., None, :]
    return torch.where(torch.linalg.det(q)[:, None, None] < 0, -q, q)


def random_cameras(batch: int, seq: int, image_hw: tuple[int, int], seed: int = 0, dtype=torch.float64):
    """Extrinsics [B, S, 3, 4] and centred-principal-point intrinsics [B, S, 3, 3]."""
    gen = torch.Generator().manual_seed(seed)
    height, width = image_hw
    rotation = random_rotations(batch * seq, gen, dtype).reshape(batch, seq, 3, 3)
    translation = torch.randn(batch, seq, 3, 1, generator=gen, dtype=dtype)
    focal = (0.5 + torch.rand(batch, seq, 2, generator=gen, dtype=dtype)) * max(height, width)
    intrinsics = torch.zeros(batch, seq, 3, 3, dtype=dtype)
    intrinsics[..., 0, 0], intrinsics[..., 1, 1] = focal[..., 0], focal[..., 1]
    intrinsics[..., 0, 2], intrinsics[..., 1, 2], intrinsics[..., 2, 2] = width / 2, height / 2, 1.0
    return torch.cat([rotation, translation], dim=-1), intrinsics


# Identity and half turns about each axis, where w = 0 and the quaternion sign is most fragile.
SPECIAL_ROTATIONS = torch.tensor(
    [
        [[1.0, 0, 0], [0, 1, 0], [0, 0, 1]],
        [[1.0, 0, 0], [0, -1, 0], [0, 0, -1]],
        [[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]],
        [[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]],
    ],
    dtype=torch.float64,
)


@pytest.mark.parametrize("image_hw", [(518, 518), (350, 518), (518, 294)])
def test_pose_encoding_round_trip(image_hw):
    extrinsics, intrinsics = random_cameras(2, 5, image_hw)
    enc = geo.extri_intri_to_pose_encoding(extrinsics, intrinsics, image_hw)
    assert enc.shape == (2, 5, 9) and enc.dtype == torch.float32

    extrinsics_back, intrinsics_back = geo.pose_encoding_to_extri_intri(enc, image_hw)
    torch.testing.assert_close(extrinsics_back, extrinsics.float(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(intrinsics_back, intrinsics.float(), atol=1e-3, rtol=1e-5)
    torch.testing.assert_close(geo.extri_intri_to_pose_encoding(extrinsics_back, intrinsics_back, image_hw), enc)

    extrinsics_only, none = geo.pose_encoding_to_extri_intri(enc, build_intrinsics=False)
    assert none is None
    torch.testing.assert_close(extrinsics_only, extrinsics_back)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_quaternion_round_trip(dtype):
    gen = torch.Generator().manual_seed(1)
    rotation = torch.cat([random_rotations(500, gen), SPECIAL_ROTATIONS]).to(dtype)
    quat = geo.mat_to_quat(rotation)
    assert quat.shape == (504, 4)
    assert (quat[:, 3] >= 0).all()
    torch.testing.assert_close(quat.norm(dim=-1), torch.ones(504, dtype=dtype))
    torch.testing.assert_close(geo.quat_to_mat(quat), rotation, atol=1e-5, rtol=0)
    torch.testing.assert_close(geo.mat_to_quat(geo.quat_to_mat(quat)), quat, atol=1e-5, rtol=0)


@pytest.mark.parametrize("scale", [1.0, 3.0, 0.25])
def test_quat_to_mat_known_rotation_and_normalises(scale):
    half = math.sqrt(0.5)
    # 90 degrees about +z, xyzw: maps x to y.
    quat = torch.tensor([0.0, 0.0, half, half]) * scale
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(geo.quat_to_mat(quat), expected)
    torch.testing.assert_close(geo.mat_to_quat(expected), torch.tensor([0.0, 0.0, half, half]))


def test_known_camera():
    # Identity rotation, t = (0, 0, 2): the camera sits at world (0, 0, -2) looking down +z.
    height, width = 4, 6
    extrinsics = torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2]])
    intrinsics = torch.tensor([[3.0, 0, 3], [0, 3, 2], [0, 0, 1]])

    enc = geo.extri_intri_to_pose_encoding(extrinsics[None, None], intrinsics[None, None], (height, width))
    fov_h, fov_w = 2 * math.atan(2 / 3), math.pi / 2  # 2 atan((H/2)/fy), 2 atan((W/2)/fx)
    torch.testing.assert_close(enc[0, 0], torch.tensor([0.0, 0, 2, 0, 0, 0, 1, fov_h, fov_w]))

    depth = torch.full((height, width), 3.0)
    world = geo.depth_to_world_points(depth, extrinsics, intrinsics)
    assert world.shape == (height, width, 3)
    # Pixel (x=5, y=0): camera point ((5-3)*3/3, (0-2)*3/3, 3) = (2, -2, 3); world = p - t.
    torch.testing.assert_close(world[0, 5], torch.tensor([2.0, -2.0, 1.0]))
    # The principal point looks straight ahead.
    torch.testing.assert_close(world[2, 3], torch.tensor([0.0, 0.0, 1.0]))

    pixels, z = geo.project_points(torch.tensor([[2.0, -2.0, 1.0]]), extrinsics, intrinsics)
    torch.testing.assert_close(pixels, torch.tensor([[5.0, 0.0]]))
    torch.testing.assert_close(z, torch.tensor([3.0]))


@pytest.mark.parametrize("depth_channel", [False, True])
@pytest.mark.parametrize("shared_intrinsics", [False, True])
def test_depth_to_world_and_back(depth_channel, shared_intrinsics):
    batch, seq, height, width = 2, 3, 7, 9
    extrinsics, intrinsics = random_cameras(batch, seq, (height, width), seed=2)
    if shared_intrinsics:
        intrinsics = intrinsics[0, 0]
    gen = torch.Generator().manual_seed(3)
    depth = 1 + 4 * torch.rand(batch, seq, height, width, generator=gen, dtype=torch.float64)

    world = geo.depth_to_world_points(depth[..., None] if depth_channel else depth, extrinsics, intrinsics)
    assert world.shape == (batch, seq, height, width, 3)

    points_cam = geo.world_to_camera(world, extrinsics)
    torch.testing.assert_close(points_cam[..., 2], depth)
    torch.testing.assert_close(geo.camera_to_world(points_cam, extrinsics), world)
    torch.testing.assert_close(geo.depth_to_camera_points(depth, intrinsics), points_cam)

    if shared_intrinsics:
        intrinsics = intrinsics.expand(batch, seq, 3, 3)
    pixels, z = geo.project_points(world.flatten(-3, -2), extrinsics, intrinsics)
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    grid = torch.stack([xs, ys], dim=-1).flatten(0, 1).to(pixels)
    torch.testing.assert_close(pixels, grid.expand(batch, seq, -1, -1))
    torch.testing.assert_close(z, depth.flatten(-2))


def test_project_one_cloud_into_many_cameras():
    extrinsics, intrinsics = random_cameras(1, 4, (10, 10), seed=4)
    points = torch.randn(1, 6, 3, dtype=torch.float64)
    pixels, z = geo.project_points(points, extrinsics[0], intrinsics[0])
    assert pixels.shape == (4, 6, 2) and z.shape == (4, 6)
    single, _ = geo.project_points(points[0], extrinsics[0, 2], intrinsics[0, 2])
    torch.testing.assert_close(pixels[2], single)


def test_gradients_flow_through_decoding_and_unprojection():
    extrinsics, intrinsics = random_cameras(1, 2, (8, 8), seed=5)
    enc = geo.extri_intri_to_pose_encoding(extrinsics, intrinsics, (8, 8)).requires_grad_()
    extrinsics_dec, intrinsics_dec = geo.pose_encoding_to_extri_intri(enc, (8, 8))
    geo.depth_to_world_points(torch.ones(1, 2, 8, 8), extrinsics_dec, intrinsics_dec).sum().backward()
    assert torch.isfinite(enc.grad).all() and (enc.grad != 0).any(dim=(0, 1)).all()


@pytest.mark.parametrize("rows", [3, 4])
def test_closed_form_inverse_se3(rows):
    extrinsics, _ = random_cameras(2, 3, (10, 10), seed=6)
    if rows == 4:
        bottom = torch.tensor([0.0, 0, 0, 1], dtype=extrinsics.dtype).expand(2, 3, 1, 4)
        extrinsics = torch.cat([extrinsics, bottom], dim=-2)
    inverse = geo.closed_form_inverse_se3(extrinsics)
    assert inverse.shape == extrinsics.shape

    def homogeneous(m):
        return m if rows == 4 else torch.cat([m, torch.tensor([0.0, 0, 0, 1], dtype=m.dtype).expand(2, 3, 1, 4)], -2)

    eye = torch.eye(4, dtype=extrinsics.dtype).expand(2, 3, 4, 4)
    torch.testing.assert_close(homogeneous(extrinsics) @ homogeneous(inverse), eye)
    torch.testing.assert_close(homogeneous(inverse) @ homogeneous(extrinsics), eye)


K = torch.eye(3)
E = torch.eye(3, 4)


@pytest.mark.parametrize(
    ("call", "pattern"),
    [
        (lambda: geo.quat_to_mat(torch.zeros(2, 3)), r"quat_xyzw .*\[\.\.\., 4\].*\[2, 3\]"),
        (lambda: geo.mat_to_quat(torch.zeros(3, 4)), r"rotation .*\[\.\.\., 3, 3\].*\[3, 4\]"),
        (
            lambda: geo.extri_intri_to_pose_encoding(torch.zeros(1, 2, 4, 4), K.expand(1, 2, 3, 3), (8, 8)),
            r"extrinsics .*\[B, S, 3, 4\].*\[1, 2, 4, 4\]",
        ),
        (
            lambda: geo.extri_intri_to_pose_encoding(E.expand(1, 2, 3, 4), K.expand(1, 3, 3, 3), (8, 8)),
            r"intrinsics .*\[1, 2, 3, 3\].*\[1, 3, 3, 3\]",
        ),
        (
            lambda: geo.pose_encoding_to_extri_intri(torch.zeros(1, 2, 8), (8, 8)),
            r"pose_enc .*\[B, S, 9\].*\[1, 2, 8\]",
        ),
        (lambda: geo.pose_encoding_to_extri_intri(torch.zeros(1, 2, 9)), r"image_size_hw"),
        (lambda: geo.depth_to_camera_points(torch.ones(5), K), r"depth .*\[\.\.\., H, W\].*\[5\]"),
        (lambda: geo.depth_to_camera_points(torch.ones(2, 4, 4), K.expand(3, 3, 3)), r"depth \[2\].*intrinsics \[3\]"),
        (lambda: geo.camera_to_world(torch.ones(4, 2), E), r"points_cam .*\[\.\.\., 3\].*\[4, 2\]"),
        (lambda: geo.world_to_camera(torch.ones(4, 3), torch.eye(4)), r"extrinsics .*\[\.\.\., 3, 4\].*\[4, 4\]"),
        (lambda: geo.project_points(torch.ones(4, 3), E, torch.eye(4)), r"intrinsics .*\[\.\.\., 3, 3\].*\[4, 4\]"),
        (
            lambda: geo.closed_form_inverse_se3(torch.eye(3)),
            r"extrinsics .*\[\.\.\., 3, 4\] or \[\.\.\., 4, 4\].*\[3, 3\]",
        ),
    ],
)
def test_bad_shapes_raise_value_error(call, pattern):
    with pytest.raises(ValueError, match=pattern):
        call()
