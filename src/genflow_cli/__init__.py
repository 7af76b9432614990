"""genflow: 6D pose estimation of novel objects from images and CAD meshes (GenFlow, CVPR 2024).

The Python API (api.py) is importable from here; it loads on first use, so that `genflow --help`
does not pay for torch:

    import genflow_cli as genflow
    est = genflow.Estimator(meshes="examples/lmo/models")
"""

__version__ = "0.1.0"

_API = ("Estimator", "PipelineConfig", "Pose", "load_detections", "read_camera", "read_image")
__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'genflow_cli' has no attribute {name!r}")
