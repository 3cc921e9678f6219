"""Measuring the prior: drive each motor in turn and record which way the target image moves.

Host-level on purpose: the same routine calibrates the simulator (through the jitted env step)
and the real robot (through the serial driver and the camera), given two callables.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np


@dataclasses.dataclass(frozen=True)
class Calibration:
    table: np.ndarray  # (4, 2) signs of the image motion (w, l) per motor '+'
    response: np.ndarray  # (4, 2) measured image displacement per motor after the drive


def direction_table(response: np.ndarray, threshold: float = 0.3) -> np.ndarray:
    """Signs of a motor's image response, keeping only axes that carry at least `threshold` of
    that motor's largest response (a motor mostly moves the image along one axis)."""
    response = np.asarray(response, dtype=np.float64)
    largest = np.max(np.abs(response), axis=1, keepdims=True)
    significant = np.abs(response) >= threshold * np.maximum(largest, 1e-12)
    return (np.sign(response) * significant * (largest > 1e-9)).astype(np.float32)


def calibrate(
    reset: Callable[[], np.ndarray],
    step: Callable[[np.ndarray], np.ndarray],
    num_motors: int = 4,
    drive_steps: int = 5,
    magnitude: float = 1.0,
    threshold: float = 0.3,
) -> Calibration:
    """For each motor: reset (target centred under the tip), drive it '+' for `drive_steps`
    control steps, and record how far the target image moved in (w, l).

    `reset()` returns an observation `[w, l, ...]`; `step(action)` applies one action and returns
    the next observation.
    """
    if drive_steps < 1:
        raise ValueError(f"drive_steps must be >= 1, got {drive_steps}")
    if not 0.0 < magnitude <= 1.0:
        raise ValueError(f"magnitude must be in (0, 1], got {magnitude}")
    response = np.zeros((num_motors, 2))
    for motor in range(num_motors):
        start = np.asarray(reset())[:2]
        action = np.zeros(num_motors, dtype=np.float32)
        action[motor] = magnitude
        obs = start
        for _ in range(drive_steps):
            obs = np.asarray(step(action))
        response[motor] = obs[:2] - start
    reset()
    return Calibration(table=direction_table(response, threshold), response=response)
