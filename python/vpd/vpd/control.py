"""The paper's lateral controller from Python: the CILQR of eqs. 19-24 (with the VPC correction
when ``vpc=True``), the solver `vpd replay` runs, solved as ``vpd control solve --lateral`` states it."""
from __future__ import annotations

import json
from typing import Optional, Sequence

from . import _vpd


class LateralCilqr:
    """``params``: any subset of vpd_control::ControlParams as a dict (the rest are the paper's
    Table VII). One solver is kept, so ``warm=True`` starts from the previous plan."""

    def __init__(self, params: Optional[dict] = None, vpc: bool = False):
        self._solver = _vpd.LateralCilqr(json.dumps(params) if params is not None else None, vpc)

    def solve(self, state: Sequence[float], speed: float, curvature: Sequence[float] = (0.0, 0.0), warm: bool = False) -> dict:
        """``state``: (offset, heading) or (offset, offset_rate, heading, heading_rate) in m, m/s,
        rad, rad/s, left positive; ``speed`` m/s; ``curvature`` 1/m at the car and 10 m ahead (VPC).
        Returns the plan, the cost, the solver's report and the command."""
        s = [float(v) for v in state]
        if len(s) == 2:
            s = [s[0], 0.0, s[1], 0.0]
        if len(s) != 4:
            raise ValueError(f"state takes offset,heading or offset,offset_rate,heading,heading_rate; got {len(s)} values")
        k = tuple(float(v) for v in curvature)
        if len(k) != 2:
            raise ValueError(f"curvature takes (at the car, 10 m ahead); got {len(k)} values")
        return json.loads(self._solver.solve_json(s, float(speed), k, warm))
