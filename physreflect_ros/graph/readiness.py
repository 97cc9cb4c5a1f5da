"""Start-up checks that turn a graph which would hold silently into one that refuses at once, by name."""

from __future__ import annotations

import os

GL_FIX = ("on a machine without a display set MUJOCO_GL=egl (needs libegl1) or osmesa (libosmesa6) before "
          "starting, or turn the camera off (camera_rate_hz 0)")


def camera_problem(task: str, size: int = 64, mjcf_path: str | None = None, camera: str = "overhead") -> str:
    """'' when this process can render the camera, else what fails and what to set.

    MuJoCo picks its GL backend when it is first imported, and a backend this machine lacks fails
    there or at the first frame; both are caught, so the caller can refuse to start with the fix.
    """
    gl = os.environ.get("MUJOCO_GL", "") or "unset"
    try:
        from physreflect_ros.sim.env import make_env
    except Exception as exc:  # the GL backend breaks MuJoCo's own import
        return f"MuJoCo does not start with MUJOCO_GL={gl} ({type(exc).__name__}: {str(exc)[:160]}); {GL_FIX}"
    env = make_env(task, 0, None, mjcf_path)
    try:
        env.reset()
        env.render(camera, size, size)
    except Exception as exc:  # every backend fails its own way (FatalError, AttributeError, ...)
        return (f"the {camera} camera cannot render in this process (MUJOCO_GL={gl}: {type(exc).__name__}: "
                f"{str(exc)[:160]}); {GL_FIX}")
    finally:
        env.close()
    return ""
