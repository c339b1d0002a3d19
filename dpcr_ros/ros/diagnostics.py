"""verifier_node's account of itself: a status on /diagnostics for every pair (why it was accepted, rejected or
refused) and a periodic one (inputs, queue, refusals, start-up problems), log lines through a throttle, so a flood of
drops is a few lines with counts. docs/ROS_INTERFACE.md lists the keys."""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from dpcr_ros.ros.conversions import format_stamp

# Levels as ints (the message constants are 1-byte bytes objects).
OK, WARN, ERROR = (ord(DiagnosticStatus.OK), ord(DiagnosticStatus.WARN), ord(DiagnosticStatus.ERROR))

# Refusals by kind: one throttled log key and one /diagnostics counter each.
BAD_INPUT, STALE_STAMP, WORKER_BUSY, NO_MODEL, INTERNAL_ERROR = (
    "bad_input", "stale_stamp", "worker_busy", "no_model", "internal_error")
REFUSAL_KINDS = (BAD_INPUT, STALE_STAMP, WORKER_BUSY, NO_MODEL, INTERNAL_ERROR)
SYNC_DROPS = "sync_drops"


class WarningThrottle:
    """At most one log line per key and ``period_s``; the lines held back are counted and named in the next line
    of that key (or by ``flush`` once the period is over), so a flood of drops is a few lines with counts."""

    def __init__(self, period_s: float):
        self.period_s = float(period_s)
        self._last_logged_s: dict[str, float] = {}
        self._held = collections.Counter()
        self.held_total = 0

    def admit(self, key: str, now_s: float) -> int | None:
        """None when this line is to be held back (it is counted), else the count held back since the last line."""
        last = self._last_logged_s.get(key)
        if last is not None and now_s - last < self.period_s:
            self._held[key] += 1
            self.held_total += 1
            return None
        self._last_logged_s[key] = now_s
        return self._held.pop(key, 0)

    def flush(self, now_s: float) -> list[tuple[str, int]]:
        """(key, count) of the lines held back whose period is over; they count as logged now."""
        due = [(key, count) for key, count in self._held.items() if now_s - self._last_logged_s[key] >= self.period_s]
        for key, _ in due:
            del self._held[key]
            self._last_logged_s[key] = now_s
        return due


class Reporter:
    """Publishes statuses for ``node`` on a publisher (set once the outputs exist) and logs through a throttle."""

    def __init__(self, node, throttle_period_s: float):
        self.node = node
        self.throttle = WarningThrottle(throttle_period_s)
        self.publisher = None

    def publish(self, level: int, message: str, values: dict[str, str], name: str = "verification") -> None:
        status = DiagnosticStatus(level=bytes([level]), name=f"{self.node.get_name()}: {name}", message=message,
                                  hardware_id=self.node.get_fully_qualified_name())
        status.values = [KeyValue(key=key, value=str(value)) for key, value in values.items()]
        array = DiagnosticArray()
        array.header.stamp = self.node.get_clock().now().to_msg()
        array.status = [status]
        self.publisher.publish(array)

    def warn(self, key: str, message: str, level: int = WARN) -> None:
        """A log line through the throttle: the first of its kind at once, then at most one per period, each with
        the count of those held back."""
        held = self.throttle.admit(key, time.monotonic())
        if held is None:
            return
        if held:
            message += f" [{held} more like this in the last {self.throttle.period_s:g} s, not logged]"
        self.log(level, message)

    def log(self, level: int, message: str) -> None:
        # one call site per severity: rclpy refuses a call site whose severity changes between calls
        if level == ERROR:
            self.node.get_logger().error(message)
        else:
            self.node.get_logger().warning(message)

    def flush(self) -> None:
        """Log the counts of the warnings held back whose period is over."""
        for key, count in self.throttle.flush(time.monotonic()):
            self.node.get_logger().warning(f"{count} more {key.replace('_', ' ')} warnings in the last "
                                           f"{self.throttle.period_s:g} s, not logged")


def verdict_status(verdict, accept_threshold: float, scorer_name: str, notes: list[str]) -> tuple[int, str]:
    """(level, message) of a verified pair: accepted and why, or rejected and why."""
    selection = verdict.selection
    if verdict.accepted:
        level, message = OK, f"accepted hypothesis {selection.index} with score {verdict.score:.4g}"
    elif selection.index is None:
        level, message = WARN, ("rejected: no hypothesis left to score "
                                f"({verdict.counts.get('svc_rejected', 0)} removed by SVC, "
                                f"{verdict.counts.get('invalid', 0)} invalid)")
    elif verdict.score >= accept_threshold:
        # a published refinement never wins an accept its selection did not reach (RefinementConfig.lifts_accept)
        level, message = WARN, (f"rejected: refined score {verdict.score:.4g} but the selection's own score "
                                f"{selection.score:.4g} < accept_threshold {accept_threshold:.4g}")
    else:
        level, message = WARN, f"rejected: best score {verdict.score:.4g} < accept_threshold {accept_threshold:.4g}"
    if scorer_name.endswith("(fallback)"):
        level = max(level, WARN)
        message += f" [scorer {scorer_name}: the decision model did not load]"
    if notes:
        message += "; " + "; ".join(notes)
    return level, message


def verdict_values(verdict, accept_threshold: float, fit, timings_s: dict[str, float]) -> dict[str, str]:
    """The keys of a verified pair's status that come from the verdict: selection, scores, fit, refinement,
    counts, latency per stage."""
    selection = verdict.selection
    values = {"accepted": str(bool(verdict.accepted)), "selected_index": str(selection.index),
              "best_score": f"{verdict.score:.6g}", "selection_score": f"{selection.score:.6g}",
              "accept_threshold": str(accept_threshold), "early_stopped": str(selection.early_stopped)}
    if fit is not None:
        values.update({"fit_fitness": f"{fit.fitness:.4f}", "fit_rmse_m": f"{fit.rmse_m:.6f}"})
    refinement = verdict.refinement
    if refinement is not None:  # the unrefined selection stays visible beside it
        values.update({"refined": str(bool(refinement.published)), "refined_score": f"{refinement.score:.6g}",
                       "refinement_correction_deg": f"{refinement.correction_deg:.4f}",
                       "refinement_correction_m": f"{refinement.correction_m:.5f}",
                       "refinement_fitness": f"{refinement.fitness:.4f}"})
    values.update({f"count_{key}": str(value) for key, value in verdict.counts.items()})
    values.update({f"latency_{stage}_s": f"{seconds:.6f}" for stage, seconds in timings_s.items()})
    return values


@dataclass
class Counters:
    """What the node counts for its periodic status (updated under the node's lock)."""

    pairs_verified: int = 0
    pairs_cancelled: int = 0
    consecutive_rejections: int = 0
    refusals: dict = field(default_factory=lambda: dict.fromkeys(REFUSAL_KINDS, 0))
    last_sync_drops: list = field(default_factory=list)  # the latest few synchroniser drop summaries

    def verdict(self, accepted: bool) -> int:
        """Count a verified pair; returns the consecutive rejections after it."""
        self.pairs_verified += 1
        self.consecutive_rejections = 0 if accepted else self.consecutive_rejections + 1
        return self.consecutive_rejections

    def refusal(self, kind: str) -> int:
        """Count a refused pair; returns the consecutive rejections after it."""
        self.refusals[kind] += 1
        self.consecutive_rejections += 1
        return self.consecutive_rejections

    def values(self) -> dict[str, str]:
        values = {"pairs_verified": str(self.pairs_verified), "pairs_refused": str(sum(self.refusals.values())),
                  "pairs_cancelled": str(self.pairs_cancelled),
                  "pending_dropped": str(self.refusals[WORKER_BUSY]),
                  "consecutive_rejections": str(self.consecutive_rejections)}
        values.update({f"refused_{kind}": str(count) for kind, count in self.refusals.items()})
        return values


def periodic_status(counters: Counters, pending_pairs: int, in_progress, drops: dict, queued: dict,
                    startup_problems: list, scorer_name: str, held_total: int) -> tuple[int, str, dict]:
    """(level, message, values) of the periodic status: inputs (synchroniser drops, queues), refusals, the pair in
    progress, and the start-up problems, which stay in every status until the node is configured again."""
    values = {**counters.values(), "pending_pairs": str(pending_pairs), "warnings_not_logged": str(held_total)}
    if in_progress is not None:
        values["verifying_stamp"] = format_stamp(in_progress[0])
        values["verifying_for_s"] = f"{time.monotonic() - in_progress[1]:.3f}"
    values.update({f"sync_dropped_{reason}": str(count) for reason, count in drops.items()})
    values.update({f"sync_queued_{stream}": str(count) for stream, count in queued.items()})
    values["scorer"] = scorer_name
    level, message = OK, "inputs pairing"
    if drops:
        level, message = WARN, f"synchroniser dropped {sum(drops.values())} messages: " + (
            counters.last_sync_drops[0] if counters.last_sync_drops else "")
    if startup_problems:
        level = max(level, max(lvl for lvl, _ in startup_problems))
        message = "; ".join(text for _, text in startup_problems) + "; " + message
    return level, message, values
