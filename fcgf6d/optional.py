"""Optional heavy dependencies, imported on first use.

Open3D is needed only for ICP refinement, the Open3D RANSAC backend, the FPFH baseline and the
synthetic renderer; serving without `refine` never touches it. Importing it costs about 1 s and
its wheel about 900 MB, so `import service.app` must not pay for it (the `serve` extra leaves it
out, the `icp` and `train` extras bring it).
"""

from __future__ import annotations

from types import ModuleType

__all__ = ["open3d"]


def open3d() -> ModuleType:
    """The `open3d` module, imported now (cached by Python after the first call).

    Raises:
        ImportError: open3d is not installed, naming the extra that installs it.
    """
    try:
        import open3d as o3d
    except ImportError as exc:
        raise ImportError(
            "open3d is not installed; it is needed for ICP refinement, the Open3D RANSAC backend, the FPFH "
            "baseline and rendering: pip install 'fcgf6d-pose[icp]' (serving) or '[train]'"
        ) from exc
    return o3d
