"""verifier_lifecycle_node: verifier_node as a managed (lifecycle) node, the convention of nav2 and Autoware.

Same name (``verifier_node``), parameters, topics and diagnostics as verifier_node; only when it works differs:

- unconfigured: parameters declared and settable (also the ones verifier_node reads only at start-up);
- ``configure``: reads the parameters, loads and warms up the decision model, builds the synchroniser and the
  publishers. FAILURE (back to unconfigured, with the reasons logged) when a parameter is unusable or the model does
  not load and no ``fallback_scorer`` is set;
- ``activate``: subscribes to the inputs, starts the worker and the periodic status; pairs are verified and answered;
- ``deactivate``: unsubscribes, drops pending pairs and cancels the running verification at its next batch; the
  outputs publish nothing while inactive;
- ``cleanup``: releases the model and the publishers (back to unconfigured: parameters may be changed again);
- ``shutdown``: from any state, undoes what was done.

    ros2 run dpcr_ros verifier_lifecycle_node --ros-args --params-file .../verifier.yaml
    ros2 lifecycle set /verifier_node configure && ros2 lifecycle set /verifier_node activate
"""

from __future__ import annotations

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from dpcr_ros.ros.diagnostics import ERROR
from dpcr_ros.ros.process import SHUTDOWN_GRACE_S, run_node
from dpcr_ros.ros.verifier_node import NODE_NAME, _VerifierServer


class VerifierLifecycleNode(_VerifierServer, LifecycleNode):
    """verifier_node as a lifecycle node; see the module docstring. ``kwargs`` go to rclpy's LifecycleNode."""

    _lifecycle = True

    def __init__(self, **kwargs) -> None:
        LifecycleNode.__init__(self, NODE_NAME, **kwargs)
        self._init_server()
        self._scorer = None
        self.get_logger().info("unconfigured: waiting for the configure transition")

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._configure()
        errors = [message for level, message in self._startup_problems if level == ERROR]
        if errors:
            self._configured = False
            self._scorer = None
            self.get_logger().error("configure failed: " + "; ".join(errors))
            return TransitionCallbackReturn.FAILURE
        self._create_outputs(self.create_lifecycle_publisher)
        self.get_logger().info(f"configured: {self._summary()}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        result = super().on_activate(state)  # activates the lifecycle publishers
        self._start()
        self.get_logger().info("active: verifying pairs")
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop()
        self.get_logger().info("inactive: inputs unsubscribed, running verification cancelled")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info("unconfigured: model and publishers released")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.stop()
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _release(self) -> None:
        self._destroy_outputs(self.destroy_lifecycle_publisher)
        self._scorer = None
        self._configured = False

    def stop(self, timeout_s: float = SHUTDOWN_GRACE_S) -> bool:
        """Stop verifying (idempotent, any state). True when no verification was left running."""
        return self._stop(timeout_s)

    def destroy_node(self) -> None:
        self.stop()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """Console script ``verifier_lifecycle_node`` (ros2 run dpcr_ros verifier_lifecycle_node ...)."""
    run_node(VerifierLifecycleNode, args)


if __name__ == "__main__":
    main()
