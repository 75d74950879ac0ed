"""fastunc: uncertainty-aware visual localization with a CPU-fast U-NeRF.

Conventions (fixed once for the whole package; loaders convert at the edges):

* poses are camera-to-world 4x4 matrices, OpenCV camera axes (x right, y down, z forward), metres;
* depth images hold z-depth (along the optical axis) in metres; 0 marks invalid pixels;
* a ray sample's parameter ``t`` is distance along a *unit* direction (``t = z / d_z``);
* pixel centres are at ``(u + 0.5, v + 0.5)``;
* quaternions in pose files are in TUM order ``qx qy qz qw``.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
