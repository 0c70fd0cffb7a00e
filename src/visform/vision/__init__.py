"""From pixels to the feature: a built-in renderer of the follower's camera and a ball detector.

Needs the ``vision`` extra (OpenCV): ``pip install 'visform[vision]'``.
"""

from __future__ import annotations


def require_cv2():
    """Import OpenCV or say which extra installs it."""
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("visform.vision needs OpenCV: pip install 'visform[vision]'") from exc
    return cv2
