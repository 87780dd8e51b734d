"""facerecon: forensic facial reconstruction from CT.

This directory (``app/``) is the ``facerecon`` package itself: the command line, rendering and GUI.
The core lives in :mod:`facerecon.volume` (CT input, surfaces) and :mod:`facerecon.fitting`
(landmarks, tissue depths, the warp, evaluation). Imports point one way: app -> fitting -> volume.
"""

__version__ = "0.1.0"
