"""The run output store: frames, VTK export and atomic writes of every file of a run folder.

Importing this package is light: meshio is only imported when a ``.vtu`` frame is written.
"""

from hybridfluid.io.atomic import atomic_path, write_atomic, write_json, write_text
from hybridfluid.io.frames import Frame, FrameWriter, read_frame, read_frames

__all__ = [
    "Frame",
    "FrameWriter",
    "atomic_path",
    "read_frame",
    "read_frames",
    "write_atomic",
    "write_json",
    "write_text",
]
