"""The ranges every protocol enforces on a frame before any work is done for it.

One table for ``/v1`` (schemas), ``/v2`` (KServe tensors), NeuroNCAP and the engine's own
check, so a value that one protocol refuses is refused by all of them. The bounds are wide
(physically plausible for a road vehicle, with a margin of several times) but finite: a value
outside them cannot come from a real frame, and inside them every float32 computation of the
model stays finite.
"""

from __future__ import annotations

import math

INT64_MAX = 2**63 - 1
TIMESTAMP_US_MAX = INT64_MAX  # integer microseconds (int64, as Triton and NeuroNCAP send them)
TIMEOUT_MS_MAX = 24 * 3600 * 1000  # the schema's bound; the engine then caps at the server's

# ego_status (docs/ARCHITECTURE.md §4): accel (3) m/s², rotation rate (3) rad/s, velocity (3) m/s and the
# steering angle (1) rad (nuScenes sends the steering-wheel angle, up to about ±8 rad).
EGO_STATUS_NAMES = ("accel_x", "accel_y", "accel_z", "rot_rate_x", "rot_rate_y", "rot_rate_z",
                    "vel_x", "vel_y", "vel_z", "steering")
EGO_STATUS_ABS_MAX = (100.0,) * 3 + (20.0,) * 3 + (150.0,) * 3 + (20.0,)

POSE_ABS_MAX = 1e7  # entries of ego2world / camera2ego (metres, rotation entries within it)
INTRINSICS_ABS_MAX = 1e7  # entries of a pinhole K (pixels)
EGO2IMG_ABS_MAX = 1e12  # entries of the model input ego2img = K4 @ inv(camera2ego)
CANBUS_ABS_MAX = 1e7  # NeuroNCAP canbus values (position in metres dominates)

# JSON: nesting and number of values, checked on the raw bytes before any parser runs.
MAX_JSON_DEPTH = 32
MAX_JSON_VALUES = 4_000_000  # numbers/literals outside strings (~200 MB of Python objects)
MAX_META_BYTES = 1 << 20  # the multipart ``meta`` part

# Images: checked on the JPEG/PNG header (or the tensor's shape) before decoding.
MAX_IMAGE_SIDE = 16384
MAX_IMAGE_ASPECT = 8.0  # width/height and height/width (the resize to the model width would
# otherwise turn a 1-pixel-wide image into millions of rows)


def check_ego_status(values, field: str = "ego_status") -> str | None:
    """The first out-of-range component as a message naming it, or None."""
    for i, (v, bound) in enumerate(zip(values, EGO_STATUS_ABS_MAX)):
        v = float(v)
        if not math.isfinite(v) or abs(v) > bound:
            return (f"{field}[{i}] ({EGO_STATUS_NAMES[i]}): {v!r} is outside the plausible "
                    f"range [-{bound:g}, {bound:g}]")
    return None
