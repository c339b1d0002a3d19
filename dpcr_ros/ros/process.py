"""How a verifier node's process runs and ends: start-up interruptible by SIGINT / SIGTERM, a two-thread executor,
and a shutdown in order that ends the process with exit code 0 within about a second, even in the middle of a long
verification (cancelled at its next batch)."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.signals import SignalHandlerOptions, install_signal_handlers

# Seconds a shutdown waits for the running verification to end at its next batch (VerificationCancelled); a
# verification still inside one long native call after that is left behind and the process exits 0 without it.
SHUTDOWN_GRACE_S = 0.6
# Seconds after the context's shutdown at which the process ends even if the orderly shutdown hangs
EXIT_WATCHDOG_S = 3.0


@contextlib.contextmanager
def _signals_interrupt():
    """SIGINT / SIGTERM raise KeyboardInterrupt in the main thread (between two torch calls, so at once) while the
    node starts up: loading and warming the model is in the main thread, outside any executor."""
    previous = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM)}

    def interrupt(number, frame):
        raise KeyboardInterrupt(signal.Signals(number).name)

    for number in previous:
        signal.signal(number, interrupt)
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler if handler is not None else signal.SIG_DFL)


def run_node(make_node, args: list[str] | None = None) -> None:
    """Console-script body: start a node made by ``make_node()``, spin it until SIGINT / SIGTERM or an external
    shutdown, shut down in order, and end the process with exit code 0.

    Order: the running verification is cancelled (it ends at its next batch, ``node.stop``), then the executor, the
    node and rclpy. A signal during start-up (model load and warm-up) ends it there. The process then exits at once
    (os._exit after flushing): tearing down the interpreter's torch and open3d modules takes seconds, and an
    interpreter torn down under a torch call still running in another thread aborts ("terminate called without an
    active exception"), which a verification or lifecycle transition inside one long native call would cause."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        with _signals_interrupt():
            node = make_node()
    except KeyboardInterrupt:
        rclpy.try_shutdown()
        _exit_now()
    # From here rclpy's handlers: they wake the executor, which a Python handler could not do.
    install_signal_handlers(SignalHandlerOptions.ALL)
    stopping = _start_exit_watchdog(node.context)
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        stopping.set()
        stopped = node.stop()
        stopped = executor.shutdown(timeout_sec=SHUTDOWN_GRACE_S) and stopped
        if stopped:
            node.destroy_node()
        else:
            node.get_logger().warning("still busy at shutdown (a verification or transition inside one long call); "
                                      "exiting without waiting for it")
        rclpy.try_shutdown()
        _exit_now()


def _start_exit_watchdog(context, timeout_s: float = EXIT_WATCHDOG_S) -> threading.Event:
    """A daemon thread that ends the process ``timeout_s`` after the shutdown began (the returned event set, or the
    context shut down by a signal or from outside) if the orderly shutdown has not ended it by then: whatever that
    waits on (a DDS entity, a thread inside a native call), the process still ends promptly with exit code 0."""
    stopping = threading.Event()

    def watch() -> None:
        while context.ok() and not stopping.wait(0.1):
            pass
        time.sleep(timeout_s)
        sys.stderr.write(f"[dpcr_ros] shutdown not finished {timeout_s:.0f} s after it began; exiting without it\n")
        _exit_now()

    threading.Thread(target=watch, name="exit_watchdog", daemon=True).start()
    return stopping


def _exit_now() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
