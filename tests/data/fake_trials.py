"""A fake trial function for the campaign tests: a toy pour driven through the real PourLogger.

Top-level functions only (they are pickled into worker processes). Every random draw comes from
``spec.sim_seed``, so a trial's data depend on its spec alone.
"""

from __future__ import annotations

import os
import time

import numpy as np

from pourfeel.data.campaign import TrialSpec
from pourfeel.data.logger import PourLogger, TickExtras
from pourfeel.robot.base import SensorSnapshot
from pourfeel.units import GRAVITY, newton_to_ml

_J = np.random.default_rng(12345).normal(size=(6, 7))
DT = 0.01


def toy_wrench(q: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """A fixed linear map standing in for J^{+T}."""
    return _J @ tau


def fake_run_trial(spec: TrialSpec):
    """A deterministic toy pour: ~1 s of baseline, 2 s pre-tilt, a short pour, 4 s post-target."""
    rng = np.random.default_rng(spec.sim_seed)
    logger = PourLogger(toy_wrench)
    q = np.array([0.0, 0.3, 0.0, 1.2, 0.0, 0.9, 0.0])
    held = spec.source_n
    poured = 0.0
    arrivals: list[tuple[float, float]] = []  # (arrival time, cumulative poured)
    tilt = 0.0
    rate = 10.0 * spec.speed_nps  # toy: 10x faster than the paper so tests stay short
    extras = TickExtras()
    k = 0
    while not logger.done:
        k += 1
        t = DT * k
        pouring = logger.phase.name in ("POURING",)
        if pouring:
            tilt += 0.5 * DT
            if tilt > 0.2:
                poured = min(spec.target_n, poured + rate * DT)
        elif logger.phase.name == "POST_TARGET":
            tilt = max(0.0, tilt - 0.5 * DT)
        h = 0.12 + 0.05 * tilt
        tf = np.sqrt(2 * h / GRAVITY)
        arrivals.append((t + tf, poured))
        arrived = max([p for (ta, p) in arrivals if ta <= t], default=0.0)
        q[6] = tilt
        tau = (held - poured) * np.linspace(0.1, 0.7, 7) + rng.normal(0, 0.05, size=(10, 7))
        ft = np.zeros((2, 6))
        ft[:, 2] = 5.0 + arrived + rng.normal(0, 0.01, size=2)
        bt = 2000.0 + 10.0 * (held - poured) + rng.normal(0, 2.0, size=(1, 2, 19))
        snap = SensorSnapshot(
            t=t, q=q.copy(), dq=np.zeros(7), tau=tau, tau_t=t - DT + 0.001 * np.arange(1, 11),
            ft=ft, ft_t=np.array([t - 0.005, t]), biotac=bt, biotac_t=np.array([t]), tilt=tilt,
        )
        extras.lip_height_m = h
        extras.true_poured_n = poured
        extras.state = 2 if pouring else 0
        extras.feedback_n = arrived
        extras.reference_n = poured
        extras.wrist_cmd = 0.5 if pouring else 0.0
        logger.tick(snap, extras)
        if k == 20:
            logger.begin_baseline()
        if logger.ready_to_tilt:
            logger.mark_tilt()
        if logger.phase.name == "POURING" and poured >= spec.target_n:
            logger.mark_target()
    return logger.to_table(), {"poured_ml": newton_to_ml(poured), "ticks": k}


def slow_run_trial(spec: TrialSpec):
    """The same data, slowly (for the interrupted-campaign test)."""
    time.sleep(0.25)
    return fake_run_trial(spec)


def hanging_run_trial(spec: TrialSpec):
    """A trial that takes a minute (for the cancelled-campaign test)."""
    time.sleep(60.0)
    return fake_run_trial(spec)


def failing_run_trial(spec: TrialSpec):
    """Trials 1 and 4 raise."""
    if spec.index in (1, 4):
        raise ValueError(f"simulated failure in trial {spec.index}")
    return fake_run_trial(spec)


def crashing_run_trial(spec: TrialSpec):
    """Trial 2 kills its worker process outright (as a crash in native code would)."""
    if spec.index == 2:
        os._exit(3)
    return fake_run_trial(spec)


def not_a_table_run_trial(spec: TrialSpec):
    """Returns the wrong thing."""
    return {"rows": 1}, {}


def fake_table(index: int, seed: int = 0):
    """Trial ``index``'s table of the campaign with ``seed``."""
    from pourfeel.data.campaign import sample_trial

    return fake_run_trial(sample_trial(seed, index))[0]
