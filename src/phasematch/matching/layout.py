"""The cost's terms, declared once: their names, coordinates and weights.

    term       coordinates               weight              in the index's x vectors
    phase      N*L of a window Q         1 (scaled in Q)     Q's first N*L
    speed      1 of a window (or none)   lambda_speed        Q's last, sqrt(lambda_speed) s
    pose       D of J                    lambda_pose         sqrt(lambda_pose) J (posed modes)
    frequency  1 (a ratio, not an L2)    lambda_frequency    c log f (scaled modes; bounds.py)
    bias       1 of x when biases differ 1                   sqrt(b_k - b_min), the query's 0
               (b_k per frame, controls)                     (+ b_min on every bound)
    side       3 of x when it is on      lambda_side         cost.side_points (the query's
               (with the bias rows)                          likewise; none: 0)

The windows (windows.py) carry the phase and speed coordinates already weighted; the
index's vectors add the weighted pose (``index_scale``) and the bias coordinate; ``cost_rows``
computes every term; a Match reports each term and the answers' cost breakdown
(``breakdown``) lists them with their total, checked to be their sum.  The bias term also
carries the continuing bias of an answer that pays it (oracle.py's continue_or).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CostLayout", "CostTerm"]


@dataclass(frozen=True)
class CostTerm:
    name: str  # as in Match (<name>_cost) and the answers' cost breakdown
    size: int  # coordinates: of a window (phase, speed), J (pose), x (bias); frequency: a ratio
    weight: float  # lambda: the factor on the term's squared distance (frequency: the ratio)
    reported: bool = True  # in the answers' breakdown (the bias: only where a database has one)


@dataclass(frozen=True)
class CostLayout:
    terms: tuple[CostTerm, ...]

    @classmethod
    def of(cls, window_size: int, pose_size: int, *, speed_weight: float, lambda_pose: float,
           lambda_frequency: float, bias_coordinate: bool = False,
           biased: bool = False, side_weight: float = 0.0) -> CostLayout:
        """The layout of a database whose windows have window_size coordinates (the last the
        speed's when speed_weight > 0) and whose poses J have pose_size; bias_coordinate:
        its biases differ between frames (the index's x then ends with sqrt(b_k - b_min));
        biased: it has a bias or a continuing bias (the breakdown reports the bias term:
        answers of a database without controls keep the keys they had); side_weight: the
        side term's (reported where it is on)."""
        speed = 1 if speed_weight > 0 else 0
        if window_size - speed < 1 or pose_size < 1:
            raise ValueError(f"a cost layout needs phase and pose coordinates, got a window of "
                             f"{window_size} ({speed} for the speed) and a pose of {pose_size}")
        return cls((CostTerm("phase", window_size - speed, 1.0),
                    CostTerm("speed", speed, float(speed_weight)),
                    CostTerm("pose", pose_size, float(lambda_pose)),
                    CostTerm("frequency", 1, float(lambda_frequency)),
                    CostTerm("bias", int(bias_coordinate), 1.0, reported=biased),
                    CostTerm("side", 3 if side_weight > 0 else 0, float(side_weight),
                             reported=side_weight > 0)))

    def term(self, name: str) -> CostTerm:
        return next(t for t in self.terms if t.name == name)

    @property
    def window_size(self) -> int:
        """Coordinates of a window Q: the phase's and the speed's."""
        return self.term("phase").size + self.term("speed").size

    def window_part(self, name: str) -> slice:
        """The coordinates of a window that hold term ``name`` (phase or speed)."""
        phase = self.term("phase").size
        return slice(0, phase) if name == "phase" else slice(phase, self.window_size)

    def index_scale(self) -> float:
        """The factor on J in a posed mode's x = [Q, sqrt(lambda_pose) J]: the squared L2
        between two x is then the phase, speed and pose terms (without the pose bound)."""
        return float(np.sqrt(self.term("pose").weight))

    def breakdown(self, match) -> dict[str, float]:
        """A Match's cost by reported term, and the total, which must be the sum of all."""
        out = {t.name: float(getattr(match, f"{t.name}_cost")) for t in self.terms}
        total = float(match.cost)
        if abs(sum(out.values()) - total) > 1e-9 * max(1.0, abs(total)):
            raise ValueError(f"the cost terms {out} do not add up to the total {total}")
        return {"total": total, **{t.name: out[t.name] for t in self.terms if t.reported}}
