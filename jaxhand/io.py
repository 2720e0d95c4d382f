"""Old import path of the capture format and the file helpers, kept so that
``from jaxhand.io import ...`` and ``jaxhand.io.X`` keep working.

What it holds: nothing of its own. The capture folder format is :mod:`jaxhand.capture`,
pose dictionaries and ``truth.json`` are :mod:`jaxhand.truth`, atomic writes and readers
are :mod:`jaxhand.files`; import from those in new code.
"""

from .capture import BACKGROUND_DIR, Capture, read_capture, write_capture
from .files import (IMAGE_SUFFIXES, list_images, read_image, read_json, read_toml, write_bytes_atomic,
                    write_image_atomic, write_json_atomic)
from .truth import FINGERTIP_NAMES, POSE_UNITS, pose_from_dict, pose_to_dict

__all__ = [
    "Capture", "read_capture", "write_capture", "write_json_atomic", "write_bytes_atomic",
    "write_image_atomic", "read_json", "read_toml", "read_image", "list_images", "pose_to_dict",
    "pose_from_dict", "POSE_UNITS", "FINGERTIP_NAMES", "IMAGE_SUFFIXES", "BACKGROUND_DIR",
]
