"""From pixels to the feature: a built-in renderer of the follower's camera and a ball detector.

Needs the ``vision`` extra (OpenCV): ``pip install 'visform[vision]'``.
"""

from __future__ import annotations

import os
from typing import Any

from visform.camera import require_cv2  # OpenCV, or the error naming the extra

__all__ = ["require_cv2", "require_mujoco"]


def require_mujoco() -> Any:  # Any: mujoco's bindings have no type information
    """Import MuJoCo (offscreen rendering by EGL unless ``MUJOCO_GL`` says otherwise) or say which extra installs it."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("MuJoCo's plant and camera need MuJoCo: pip install 'visform[mujoco]'") from exc
    return mujoco
