"""The reports of an evaluation: :mod:`.html` (one self-contained page with renders and SVG drawings) and
:mod:`.pdf` (the same content on A4 pages, laid out by Qt in a child process). This package module imports
nothing, so the PDF child (``python -m facerecon.report.pdf``) starts without VTK."""
