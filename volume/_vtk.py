"""The one adapter between the core and VTK's (GL-free) filters: numpy in, numpy out.

Only ``vtkCommonCore``, ``vtkCommonDataModel`` and filter modules are imported here, never rendering.
"""

from __future__ import annotations

import os

import numpy as np

# VTK's wheels run SMP filters single-threaded unless told otherwise; flying edges gains 1.2-1.8x on 2 cores.
os.environ.setdefault("VTK_SMP_BACKEND_IN_USE", "STDThread")

from vtkmodules.util import numpy_support  # noqa: E402
from vtkmodules.vtkCommonCore import vtkPoints  # noqa: E402
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkImageData, vtkPolyData  # noqa: E402
from vtkmodules.vtkFiltersCore import (  # noqa: E402
    vtkFlyingEdges3D,
    vtkWindowedSincPolyDataFilter,
)


def image_in_index_space(samples: np.ndarray) -> vtkImageData:
    """Wrap a C-contiguous (K, J, I) array as vtkImageData with unit spacing and zero origin (no copy)."""
    samples = np.ascontiguousarray(samples)
    k, j, i = samples.shape
    image = vtkImageData()
    image.SetDimensions(i, j, k)
    scalars = numpy_support.numpy_to_vtk(samples.reshape(-1), deep=False)
    scalars.SetName("values")
    image.GetPointData().SetScalars(scalars)
    image._numpy_reference = samples  # keep the buffer alive as long as the image
    return image


def polydata_to_arrays(poly: vtkPolyData) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices and (F, 3) int64 triangle indices of a triangle-only vtkPolyData."""
    if poly.GetNumberOfPoints() == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    verts = numpy_support.vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)
    polys = poly.GetPolys()
    conn = numpy_support.vtk_to_numpy(polys.GetConnectivityArray()).astype(np.int64)
    offsets = numpy_support.vtk_to_numpy(polys.GetOffsetsArray())
    if conn.size and not np.all(np.diff(offsets) == 3):
        raise ValueError("expected a triangle mesh; the VTK output holds other polygons")
    return verts, conn.reshape(-1, 3)


def arrays_to_polydata(vertices: np.ndarray, faces: np.ndarray) -> vtkPolyData:
    """A vtkPolyData from (V, 3) vertices and (F, 3) triangles."""
    poly = vtkPolyData()
    pts = vtkPoints()
    pts.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(vertices, dtype=np.float64), deep=True))
    poly.SetPoints(pts)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    cells = vtkCellArray()
    offsets = np.arange(0, faces.size + 1, 3, dtype=np.int64)
    cells.SetData(
        numpy_support.numpy_to_vtkIdTypeArray(offsets, deep=True),
        numpy_support.numpy_to_vtkIdTypeArray(faces.reshape(-1), deep=True),
    )
    poly.SetPolys(cells)
    return poly


def flying_edges(samples: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    """Isosurface of a (K, J, I) array at `level`, vertices in continuous index coordinates (i, j, k)."""
    fe = vtkFlyingEdges3D()
    fe.SetInputData(image_in_index_space(samples))
    fe.SetValue(0, float(level))
    fe.ComputeNormalsOff()
    fe.ComputeGradientsOff()
    fe.ComputeScalarsOff()
    fe.InterpolateAttributesOff()
    fe.Update()
    return polydata_to_arrays(fe.GetOutput())


def windowed_sinc_smooth(
    vertices: np.ndarray, faces: np.ndarray, *, iterations: int, passband: float
) -> np.ndarray:
    """Taubin-style windowed-sinc smoothing (volume preserving); returns new (V, 3) vertices."""
    f = vtkWindowedSincPolyDataFilter()
    f.SetInputData(arrays_to_polydata(vertices, faces))
    f.SetNumberOfIterations(int(iterations))
    f.SetPassBand(float(passband))
    f.BoundarySmoothingOff()
    f.FeatureEdgeSmoothingOff()
    f.NonManifoldSmoothingOn()
    f.NormalizeCoordinatesOn()
    f.Update()
    smoothed, _ = polydata_to_arrays(f.GetOutput())
    return smoothed
