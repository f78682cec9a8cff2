"""Reaction-delay calibrations: the trial schedule, the uploaded stamps, the stored estimate.

A calibration belongs to the session whose page ran it (a study's practice or a free session)
and, in a study, to the participant; the participant's latest usable one sets the credit of
their later sessions (``server/studies.py``). The estimator is
:func:`coachlab.learners.delay.estimate_delay`; this module only computes each trial's delay
from the client's stamps and keeps everything.
"""

from __future__ import annotations

import math
import secrets
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from coachlab.learners.delay import estimate_delay
from coachlab.storage.models import DelayCalibrationRow

#: Name and version of the estimator stored with each calibration.
METHOD = "median-mad-v1"
#: Default number of trials (10-15 asked for; Whelan 2008 notes that medians of fewer than ~10
#: RTs are biased upwards for skewed distributions, so 12 leaves room for a few rejections).
DEFAULT_TRIALS = 12
MIN_TRIALS, MAX_TRIALS = 5, 30
#: Foreperiod range [ms]: uniform, so the onset cannot be anticipated from the rhythm (a
#: constant foreperiod invites anticipations; Niemi & Naatanen 1981, Psychol. Bull. 89:133).
FOREPERIOD_MS = (1000.0, 3000.0)
#: After the onset, the page waits this long for a press before it counts a miss [ms].
RESPONSE_WINDOW_MS = 1500.0


@dataclass(frozen=True)
class TrialStamps:
    """One trial as the page measured it, on its ``performance.now()`` clock [ms].

    Attributes:
        i_trial: 0-based index in the schedule.
        start_time: When the trial's foreperiod began.
        shown_time: Timestamp of the animation frame that first drew the stimulus (None if
            the person pressed before it appeared).
        press_time: ``KeyboardEvent.timeStamp`` of the first Space press of the trial (None:
            no press within the response window).
        shown_frame: The page's animation-frame count when the stimulus was first drawn.
        press_frame: The frame count (frames drawn so far) at the press.
    """

    i_trial: int
    start_time: float
    shown_time: float | None
    press_time: float | None
    shown_frame: int | None
    press_frame: int | None


def new_schedule(n_trials: int, seed: int) -> list[float]:
    """Foreperiods [ms], uniform on :data:`FOREPERIOD_MS`, rounded to 1 ms."""
    rng = np.random.default_rng(seed)
    lo, hi = FOREPERIOD_MS
    return [float(round(x)) for x in rng.uniform(lo, hi, n_trials)]


def create_calibration(
    engine: Engine,
    session_id: str,
    n_trials: int,
    *,
    study_id: str | None = None,
    participant_id: str | None = None,
) -> DelayCalibrationRow:
    """Store a new pending calibration with a fresh random schedule.

    Raises:
        ValueError: If ``n_trials`` is outside ``MIN_TRIALS ... MAX_TRIALS``.
    """
    if not MIN_TRIALS <= n_trials <= MAX_TRIALS:
        raise ValueError(f"n_trials must be in {MIN_TRIALS}..{MAX_TRIALS}, got {n_trials}")
    seed = secrets.randbelow(2**31)
    row = DelayCalibrationRow(
        id=secrets.token_hex(16),
        session_id=session_id,
        study_id=study_id,
        participant_id=participant_id,
        created_at=time.time(),
        status="pending",
        seed=seed,
        foreperiods_ms=new_schedule(n_trials, seed),
        trials=[],
        method=METHOD,
    )
    with Session(engine, expire_on_commit=False) as db, db.begin():
        db.add(row)
    return row


def get_calibration(engine: Engine, calibration_id: str) -> DelayCalibrationRow | None:
    """The calibration with this id, or None."""
    with Session(engine, expire_on_commit=False) as db:
        return db.get(DelayCalibrationRow, calibration_id)


def trial_delay(stamps: TrialStamps, foreperiod_ms: float) -> float:
    """A trial's delay [s]: press minus first draw of the stimulus (NaN without a press).

    A press before the stimulus was drawn counts from its scheduled onset, so it comes out
    negative (an anticipation).
    """
    if stamps.press_time is None:
        return math.nan
    if stamps.shown_time is None:
        return (stamps.press_time - (stamps.start_time + foreperiod_ms)) / 1000.0
    return (stamps.press_time - stamps.shown_time) / 1000.0


def complete_calibration(
    engine: Engine, calibration_id: str, trials: Sequence[TrialStamps], frame_ms: float | None
) -> DelayCalibrationRow:
    """Estimate the delay from the uploaded trials and store everything.

    Raises:
        KeyError: Unknown calibration.
        ValueError: Already completed, or the trials do not match the schedule.
    """
    with Session(engine, expire_on_commit=False) as db, db.begin():
        row = db.get(DelayCalibrationRow, calibration_id, with_for_update=True)
        if row is None:
            raise KeyError(calibration_id)
        if row.status != "pending":
            raise ValueError("this calibration is already complete; start a new one")
        schedule = list(row.foreperiods_ms)
        if [t.i_trial for t in trials] != list(range(len(schedule))):
            raise ValueError(f"expected trials 0..{len(schedule) - 1} in order")
        delays = np.array([trial_delay(t, fp) for t, fp in zip(trials, schedule, strict=True)])
        est = estimate_delay(delays)
        stored: list[dict[str, Any]] = []
        for t, fp, d, verdict in zip(trials, schedule, delays, est.verdicts, strict=True):
            stored.append({
                "i_trial": t.i_trial, "foreperiod_ms": fp, "start_time": t.start_time,
                "shown_time": t.shown_time, "press_time": t.press_time,
                "shown_frame": t.shown_frame, "press_frame": t.press_frame,
                "delay_s": None if math.isnan(d) else float(d), "verdict": verdict,
            })  # fmt: skip
        row.trials = stored
        row.frame_ms = frame_ms
        row.completed_at = time.time()
        row.status = "done" if est.is_usable else "failed"
        row.median_s = None if math.isnan(est.median_s) else est.median_s
        row.spread_s = None if math.isnan(est.spread_s) else est.spread_s
        row.n_used = est.n_used
        row.n_anticipations = est.count("anticipation")
        row.n_misses = est.count("miss")
        row.n_outliers = est.count("outlier")
    return row


def count_for_session(engine: Engine, session_id: str) -> int:
    """How many calibrations a session has started."""
    with Session(engine) as db:
        query = select(func.count()).where(DelayCalibrationRow.session_id == session_id)
        return int(db.scalar(query) or 0)


def latest_usable(engine: Engine, participant_id: str) -> DelayCalibrationRow | None:
    """A participant's most recent calibration with a usable estimate (None: none yet)."""
    with Session(engine, expire_on_commit=False) as db:
        return db.scalars(
            select(DelayCalibrationRow)
            .where(
                DelayCalibrationRow.participant_id == participant_id,
                DelayCalibrationRow.status == "done",
            )
            .order_by(DelayCalibrationRow.completed_at.desc())
            .limit(1)
        ).first()


def calibrations_of_participant(engine: Engine, participant_id: str) -> list[DelayCalibrationRow]:
    """A participant's calibrations, oldest first."""
    with Session(engine, expire_on_commit=False) as db:
        return list(
            db.scalars(
                select(DelayCalibrationRow)
                .where(DelayCalibrationRow.participant_id == participant_id)
                .order_by(DelayCalibrationRow.created_at, DelayCalibrationRow.id)
            )
        )


def calibrations_of_study(engine: Engine, study_id: str) -> list[DelayCalibrationRow]:
    """Every calibration of a study's participants, oldest first."""
    with Session(engine, expire_on_commit=False) as db:
        return list(
            db.scalars(
                select(DelayCalibrationRow)
                .where(DelayCalibrationRow.study_id == study_id)
                .order_by(DelayCalibrationRow.created_at, DelayCalibrationRow.id)
            )
        )
