"""What a back-end could do about the stop after a fault during a move: one vocabulary for all.

Every back-end, on a fault during a move (the device's error, a link that drops, resets or
freezes, the device gone, the robot's own fault), commands the stop as far as the link allows
and reads the robot's state back where the protocol can. The error it raises ends with exactly
one of the three :class:`StopOutcome` texts and carries the same value on ``exc.stop_outcome``
(:func:`with_stop_outcome`); docs/robots.md has the table of fault class × back-end.

- ``CONFIRMED``: the stop (or disable) was sent and the robot's own state says it stands;
- ``SENT``: the stop left this PC but nothing read back says the robot stands (no reply, no
  read-back in the protocol, or the read-back still shows motion);
- ``NOT_SENT``: the link gave no way to send it: the robot may still be moving.
"""

from __future__ import annotations

import enum


class StopOutcome(enum.StrEnum):
    """The three outcomes, in the words the errors end with (``str(o) == o.value``)."""

    CONFIRMED = "stopped, confirmed"
    SENT = "stop sent, not confirmed"
    NOT_SENT = "could not send the stop: the robot may still be moving — check it"


STOP_CONFIRMED = StopOutcome.CONFIRMED.value
STOP_SENT = StopOutcome.SENT.value
STOP_NOT_SENT = StopOutcome.NOT_SENT.value
STOP_OUTCOMES = (STOP_CONFIRMED, STOP_SENT, STOP_NOT_SENT)


def outcome_of(exc: BaseException) -> str | None:
    """The outcome an error carries (``exc.stop_outcome``), or None."""
    o = getattr(exc, "stop_outcome", None)
    return str(o) if o is not None else None


def with_stop_outcome(exc: BaseException, outcome: str | StopOutcome) -> BaseException:
    """Append ``; <outcome>`` to the error's text and set ``exc.stop_outcome`` (a plain str, one
    of :data:`STOP_OUTCOMES`); returns ``exc``. An error that already carries an outcome keeps
    it (the first one said what happened at the fault). Keeps the error's type and its other
    arguments' meaning: only ``args`` becomes the one message."""
    text = str(outcome)
    if text not in STOP_OUTCOMES:
        raise ValueError(f"not a stop outcome: {text!r}")
    if outcome_of(exc) is not None:
        return exc
    exc.args = (f"{exc}; {text}",)
    exc.stop_outcome = text  # type: ignore[attr-defined]
    return exc


__all__ = ["STOP_CONFIRMED", "STOP_NOT_SENT", "STOP_OUTCOMES", "STOP_SENT", "StopOutcome", "outcome_of",
           "with_stop_outcome"]
