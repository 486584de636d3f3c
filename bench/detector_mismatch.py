"""Mismatched detectors for `sapcope bench perception --detector-noise LEVEL[,LEVEL...]`.

The simulated detector's noise is changed while the estimator keeps the model it was
deployed with (`[perception.backproject]` px_sigma_*, the reference values): every
accuracy figure at level `1` assumes a perfectly known detector, the other levels
measure what happens when the detector is worse than assumed.

- a number `s` (e.g. `1`, `2`): the reference pixel noise (both `px_sigma_base` and
  `px_sigma_box_frac`) and the left/right swap rate scaled by `s`;
- `heavy`: heavy tails and gross errors at the reference scale: Student-t pixel noise
  with 3 degrees of freedom (variance 3x the Gaussian's), 4 % of joints put on a wrong
  spot up to a quarter of the box height away, and 3x the left/right swaps.
"""

from __future__ import annotations

from schemas.config.perception import SimNoiseConfig

HEAVY = {"px_tail_dof": 3.0, "outlier_joint_rate": 0.04, "outlier_box_frac": 0.25, "swap_scale": 3.0}


class DetectorNoiseError(ValueError):
    """A --detector-noise level is neither a positive number nor 'heavy'."""


def mismatched_noise(reference: SimNoiseConfig, level: str) -> SimNoiseConfig:
    """The detector noise of `level` (see module docstring) derived from `reference`."""
    level = str(level).strip().lower()
    if level == "heavy":
        h = HEAVY
        return reference.model_copy(update={
            "px_tail_dof": h["px_tail_dof"], "outlier_joint_rate": h["outlier_joint_rate"],
            "outlier_box_frac": h["outlier_box_frac"],
            "lr_swap_rate": min(1.0, reference.lr_swap_rate * h["swap_scale"])})
    try:
        s = float(level)
    except ValueError:
        raise DetectorNoiseError(f"--detector-noise: {level!r} is neither a scale (e.g. 2) nor 'heavy'") from None
    if not (s > 0 and s < 100):
        raise DetectorNoiseError(f"--detector-noise: scale {level!r} must be in (0, 100)")
    return reference.model_copy(update={
        "px_sigma_base": reference.px_sigma_base * s, "px_sigma_box_frac": min(0.5, reference.px_sigma_box_frac * s),
        "lr_swap_rate": min(1.0, reference.lr_swap_rate * s)})


def parse_levels(text: str) -> list[str]:
    """'1,2,heavy' -> ['1', '2', 'heavy'] (each checked)."""
    levels = [t.strip().lower() for t in str(text).split(",") if t.strip()]
    if not levels:
        raise DetectorNoiseError("--detector-noise: give at least one level, e.g. 1,2,heavy")
    for lv in levels:
        mismatched_noise(SimNoiseConfig(), lv)
    return levels
