"""Camera geometry shared by the whole toolkit (datasets, losses, metrics, the backbone): `vggt_ft.cameras`, below
both `vggt_ft.data` and `vggt_ft.backbone`.

Conventions (the same as VGGT's):

- extrinsics are OpenCV camera-from-world ``[..., 3, 4]`` matrices ``[R | t]`` (x right, y down, z forward);
- intrinsics are ``[..., 3, 3]`` pinhole matrices in pixels; fisheye cameras add Kannala-Brandt ``k1..k4``
  (``distortion [..., 4]``) to the same matrix;
- pixel ``(x, y)`` is (column, row) and integer coordinates are pixel centres, so pixel ``(0, 0)`` is the centre
  of the top-left pixel;
- depth is z-depth for pinhole cameras; wide-angle data carries ``ray_depth`` (range: distance along the unit ray),
  positive for every ray, including those past 90 degrees;
- quaternions are ``xyzw`` (scalar last);
- the 9-d pose encoding ``absT_quaR_FoV`` is ``[t (3), quaternion xyzw (4), fov_h, fov_w]`` with angles in radians.

Modules: :mod:`~vggt_ft.cameras.geometry` (rigid transforms, pose encoding, pinhole depth unprojection) and
:mod:`~vggt_ft.cameras.models` (camera models: :class:`Pinhole`, :class:`KannalaBrandt`, :class:`Equirectangular`).
All functions take torch tensors, batch over any leading dims and are differentiable.
"""

from .geometry import (
    align_to_points,
    camera_to_world,
    closed_form_inverse_se3,
    depth_to_camera_points,
    depth_to_world_points,
    extri_intri_to_pose_encoding,
    mat_to_quat,
    pose_encoding_to_extri_intri,
    project_points,
    quat_to_mat,
    world_to_camera,
)
from .models import (
    CAMERA_MODELS,
    PINHOLE_AS_KANNALA_BRANDT,
    CameraModel,
    Equirectangular,
    KannalaBrandt,
    Pinhole,
    camera_model_id,
    frame_rays,
    ray_angle,
)

__all__ = [
    "align_to_points", "camera_model_id", "CAMERA_MODELS", "camera_to_world", "CameraModel",
    "closed_form_inverse_se3", "depth_to_camera_points", "depth_to_world_points", "Equirectangular",
    "extri_intri_to_pose_encoding", "frame_rays", "KannalaBrandt", "mat_to_quat", "Pinhole",
    "PINHOLE_AS_KANNALA_BRANDT", "pose_encoding_to_extri_intri", "project_points", "quat_to_mat", "ray_angle",
    "world_to_camera",
]
