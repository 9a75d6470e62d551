"""Time left of a job, for its progress line: what the service's job status and the batch job show.

A job reports a fraction done, and where it knows its structure also a raw guess of the seconds
left: an equal-time render knows its budget (budget minus time spent), a fixed-work render its
samples done and their rate.  Without a guess the rate so far is used: time elapsed x (1 - f) / f.
Raw guesses jump (a pass that took longer, a stage that ends early); the shown estimate follows
them smoothly: between two updates it counts down with the clock, then moves towards the new guess
by ``1 - exp(-dt / SMOOTHING_S)`` of the difference, so one odd pass moves it little and a real change
of pace takes over within a few time constants.
"""

import math

SMOOTHING_S = 2.0
# No rate-based guess before this share of the job or this much time: the first instants of a
# job (starting processes, loading) say nothing about its pace.
MIN_FRACTION = 0.01
MIN_ELAPSED_S = 0.5


class RemainingTime:
    """``update(now_s, fraction, guess_s=None)`` -> the smoothed seconds left, or None while unknown.

    ``now_s`` is any monotonic clock in seconds (its origin is the job's start unless ``start_s``
    says otherwise), so recorded timestamps replay exactly (the tests do).
    """

    def __init__(self, start_s=0.0, smoothing_s=SMOOTHING_S):
        self.start_s = float(start_s)
        self.smoothing_s = float(smoothing_s)
        self.shown_s = None
        self._shown_at = None

    def update(self, now_s, fraction, guess_s=None):
        fraction = min(max(float(fraction), 0.0), 1.0)
        if fraction >= 1.0:
            self.shown_s, self._shown_at = 0.0, now_s
            return self.shown_s
        raw = self._rate_guess(now_s, fraction) if guess_s is None else max(float(guess_s), 0.0)
        if raw is None or not math.isfinite(raw):
            return self._counted_down(now_s)
        if self.shown_s is None:
            self.shown_s = raw
        else:
            counted = self._counted_down(now_s)
            pull = 1.0 - math.exp(-max(now_s - self._shown_at, 0.0) / self.smoothing_s)
            self.shown_s = counted + pull * (raw - counted)
        self._shown_at = now_s
        return self.shown_s

    def _rate_guess(self, now_s, fraction):
        elapsed = now_s - self.start_s
        if fraction < MIN_FRACTION or elapsed < MIN_ELAPSED_S:
            return None
        return elapsed * (1.0 - fraction) / fraction

    def _counted_down(self, now_s):
        """The shown estimate less the time since it was shown (never below 0); None before one."""
        if self.shown_s is None:
            return None
        return max(self.shown_s - max(now_s - self._shown_at, 0.0), 0.0)


def format_remaining(seconds):
    """``"about 1 min 05 s left"``, ``"about 12 s left"``; ``"estimating time left"`` while unknown."""
    if seconds is None:
        return "estimating time left"
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"about {seconds // 3600} h {seconds % 3600 // 60:02d} min left"
    if seconds >= 60:
        return f"about {seconds // 60} min {seconds % 60:02d} s left"
    return f"about {seconds} s left"
