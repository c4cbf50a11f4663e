"""Registration: several scan positions (scan sets or clouds) of one place into one frame.

Pure kernels: plane matching and closed-form poses (:mod:`.coarse`), point-to-plane ICP
(:mod:`.icp`), a pose graph (:mod:`.posegraph`), and the whole step (:mod:`.pipeline`).
The CLI (``lvlgpu register``) and the files are at the edge (lvlgpu.cli.register).
"""

from lvlgpu.register.geometry import apply_pose, invert_pose, make_pose, pose_error
from lvlgpu.register.pipeline import Registration, RegisterSettings, merge_clouds, register_clouds

__all__ = ["Registration", "RegisterSettings", "apply_pose", "invert_pose", "make_pose", "merge_clouds",
           "pose_error", "register_clouds"]
