"""The lane post-processing of ``vpd infer`` from Python: the paper's section II-C as
crates/vpd-perception runs it on every frame (``vpd_perception::lanes::process_mask``): DBSCAN on
the mask's lane pixels, the bird's-eye view through the camera's road-plane homography, the two
lines bounding the ego lane fitted as parallel quadratics, then offset, heading and curvature.

``fit(mask, calibration, transform)`` fits one mask; a ``Fitter`` keeps the camera's bird's-eye
view table between masks (build one per camera, ``Fitter.from_log(log)`` for the camera
``vpd infer`` uses on a log).
"""
from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence, Union

from . import _vpd

MASK_SIZE = (228, 228)


def _xyz(v, names) -> list:
    if isinstance(v, Mapping):
        return [float(v[n]) for n in names]
    out = [float(x) for x in v]
    if len(out) != len(names):
        raise ValueError(f"expected {len(names)} values ({', '.join(names)}), got {len(out)}")
    return out


class Fitter:
    """``calibration``: a foxglove.CameraCalibration as a mapping (``width``, ``height``, ``K``:
    the 3 x 3 intrinsics row-major), such as a row of ``vpd.read(log, "/camera/front/calibration")``;
    ``transform``: the base_link -> camera transform (``translation`` x, y, z in m and ``rotation``
    x, y, z, w, mappings or sequences), such as an item of a /tf row's ``transforms``. Both None: the
    camera ``vpd infer`` assumes for a log without calibration (vpd-perception's
    ``Camera::default_front``: 228 x 228, 60 deg field of view, 1.2 m high, 1.5 m ahead of
    base_link, pitched 5 deg down; not the camera ``vpd synth`` records, which is 1.3 m high at
    base_link, pitched 4 deg: give a synthetic log's own calibration, or use ``from_log``)."""

    def __init__(self, calibration: Optional[Mapping[str, Any]] = None, transform: Optional[Mapping[str, Any]] = None):
        if calibration is None and transform is None:
            self._f = _vpd.LaneFitter()
            return
        if calibration is None or transform is None:
            raise ValueError("give both the calibration and the camera's transform, or neither (the default camera)")
        k = calibration.get("K", calibration.get("k"))
        if k is None:
            raise ValueError("calibration has no K (the 3 x 3 intrinsics, row-major)")
        self._f = _vpd.LaneFitter(
            int(calibration["width"]),
            int(calibration["height"]),
            [float(x) for x in k],
            _xyz(transform["translation"], ("x", "y", "z")),
            _xyz(transform["rotation"], ("x", "y", "z", "w")),
        )

    @classmethod
    def from_log(cls, log) -> "Fitter":
        """The camera ``vpd infer`` uses for ``log``: its first calibration and the /tf transform to
        that camera, else the default camera (``camera`` says which)."""
        import os

        f = cls.__new__(cls)
        f._f = _vpd.LaneFitter.from_log(os.fspath(log))
        return f

    @property
    def camera(self) -> str:
        """Where the camera model came from."""
        return self._f.camera

    def fit(self, mask, threshold: Optional[float] = None) -> dict:
        """Fits one 228 x 228 mask (a numpy array or anything ``numpy.asarray`` takes: nonzero is
        lane; a float array is thresholded, ``> threshold``, 0.5 unless given: pass the model's
        lane threshold for logits). Returns ``valid``, ``left`` and ``right`` (``c0``, ``c1``,
        ``c2`` of y = c0 + c1 x + c2 x^2 in the bird's-eye view, x forward and y left in m from the
        camera's ground point; ``points``, ``x_min_m``, ``x_max_m``), ``offset_m`` (from the lane
        centre, left positive), ``heading_lines_rad``, ``curvature_0`` and ``curvature_10`` (1/m,
        at the car and 10 m ahead), ``lane_width_m``, ``near`` (the lane where the lines are seen
        nearest: ``d_m`` ahead of the car, ``offset_m``, ``heading_rad``, ``curvature``; recorded
        as ``near_m``, ``offset_near_m``, ``heading_near_rad``, ``curvature_near``), ``clusters``,
        ``lines`` (2 when valid, 1 when only one line was found: then ``single`` holds its
        ``side``, ``line``, ``y_m`` (lateral position from the car, left positive), ``slope`` and
        ``curvature_0``/``curvature_10``; else None): what /perception/lanes records of the frame
        (its ``offset_raw_m``, ``heading_lines_rad``, ``left``, ``right``, ``curvature_0_raw``,
        ``curvature_10_raw``, ``lane_width_m``, ``lines`` and the near fields)."""
        import numpy as np

        m = np.asarray(mask)
        if m.ndim == 3 and m.shape[2] == 1:
            m = m[:, :, 0]
        if m.shape != MASK_SIZE:
            raise ValueError(f"mask shape {m.shape}: expected {MASK_SIZE} (the model's mask size)")
        if np.issubdtype(m.dtype, np.floating):
            m = m > (0.5 if threshold is None else threshold)
        elif threshold is not None:
            m = m > threshold
        return self._f.fit(np.ascontiguousarray(m != 0, dtype=np.uint8).tobytes())


def fit(mask, calibration: Optional[Mapping[str, Any]] = None, transform: Optional[Mapping[str, Any]] = None, threshold: Optional[float] = None) -> dict:
    """One mask through the lane post-processing (see ``Fitter`` and ``Fitter.fit``)."""
    return Fitter(calibration, transform).fit(mask, threshold)
