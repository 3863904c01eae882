"""Reward-weight curriculum: piecewise-linear weights over the fraction of training done."""

from __future__ import annotations

from dataclasses import dataclass, fields

from roboseek_ms.tasks.rewards import ReachRewardWeights

# Early: reach the neighbourhood (coarse distance, light orientation and action penalties);
# late: precision (fine kernel, full orientation term) and smooth, slow motion (sim2real).
EARLY = ReachRewardWeights(w_d1=-1.0, w_d2=1.0, w_d3=1.0, w_ori=0.1, w_l2=0.001, w_rate=0.005, w_vel=0.0001)
LATE = ReachRewardWeights()


@dataclass(frozen=True)
class RewardCurriculum:
    stages: tuple[tuple[float, ReachRewardWeights], ...] = ((0.0, EARLY), (0.5, LATE))
    """(fraction of total steps, weights), fractions increasing from 0."""

    def __post_init__(self):
        if not self.stages or self.stages[0][0] != 0.0:
            raise ValueError("RewardCurriculum.stages must start at fraction 0.0")
        fr = [f for f, _ in self.stages]
        if fr != sorted(fr) or fr[-1] > 1.0:
            raise ValueError(f"RewardCurriculum.stages fractions must increase within [0, 1], got {fr}")

    def weights_at(self, fraction: float) -> ReachRewardWeights:
        fraction = min(max(fraction, 0.0), 1.0)
        stages = self.stages
        for (f0, w0), (f1, w1) in zip(stages[:-1], stages[1:]):
            if f0 <= fraction <= f1:
                a = 0.0 if f1 == f0 else (fraction - f0) / (f1 - f0)
                return ReachRewardWeights(**{
                    fl.name: (1 - a) * getattr(w0, fl.name) + a * getattr(w1, fl.name) for fl in fields(ReachRewardWeights)
                })
        return stages[-1][1] if fraction >= stages[-1][0] else stages[0][1]

    @classmethod
    def constant(cls, w: ReachRewardWeights = LATE) -> RewardCurriculum:
        return cls(((0.0, w),))
