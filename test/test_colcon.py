"""The package built the ROS way: colcon build into a temporary workspace gives the standard install tree, and its
lib/dpcr_ros/verifier_node starts and answers a pair over DDS (ROS.md: "Building the package the ROS way")."""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_SOURCES = ("package.xml", "setup.py", "setup.cfg", "README.md", "resource", "dpcr_ros", "config", "launch")


@pytest.fixture(scope="module")
def install(tmp_path_factory) -> Path:
    colcon = shutil.which("colcon") or str(Path(sys.executable).with_name("colcon"))
    if not Path(colcon).exists():
        pytest.fail("colcon is not installed (requirements.txt pins it; run scripts/bootstrap.sh)")
    workspace = tmp_path_factory.mktemp("colcon_ws")
    source = workspace / "src" / "dpcr_ros"
    source.mkdir(parents=True)
    for name in _SOURCES:  # a copy, so the build writes nothing into the checkout
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        elif path.exists():
            shutil.copy2(path, source / name)
    result = subprocess.run([colcon, "build", "--base-paths", "src", "--event-handlers", "console_cohesion-"],
                            cwd=workspace, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return workspace / "install"


def test_install_tree_has_the_ament_index_marker_and_share_files(install):
    prefix = install / "dpcr_ros"
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "dpcr_ros").is_file()
    for relative in ("package.xml", "config/verifier.yaml", "config/fastdds_large_clouds.xml",
                     "launch/verifier.launch.py"):
        assert (prefix / "share" / "dpcr_ros" / relative).is_file(), relative


@pytest.mark.parametrize("executable", ["verifier_node", "verifier_lifecycle_node", "bag_replay", "bag_record", "demo"])
def test_ros_entry_points_are_executables_under_lib(install, executable):
    path = install / "dpcr_ros" / "lib" / "dpcr_ros" / executable
    assert path.is_file() and os.access(path, os.X_OK)


def test_the_launch_file_describes_the_installed_node_with_its_shipped_parameters(install, monkeypatch):
    """launch_ros is not on PyPI, so the installed launch file runs against stand-ins of launch's classes that
    record what they are given: its Node must be the installed verifier_node with the installed verifier.yaml,
    whose parameters the node declares (test_installed_verifier_node_starts_and_answers starts it with them)."""
    import types

    import yaml

    from dpcr_ros.ros.parameters import PARAMETERS

    class Recorded:
        def __init__(self, *args, **kwargs):
            self.args, self.kwargs = args, kwargs

    def module(name, **members):
        stand_in = types.ModuleType(name)
        stand_in.__dict__.update(members)
        monkeypatch.setitem(sys.modules, name, stand_in)

    module("launch", LaunchDescription=Recorded)
    module("launch.actions", DeclareLaunchArgument=Recorded, SetEnvironmentVariable=Recorded)
    module("launch.conditions", IfCondition=Recorded)
    module("launch.substitutions", LaunchConfiguration=Recorded)
    module("launch_ros")
    module("launch_ros.actions", Node=Recorded)
    module("launch_ros.parameter_descriptions", ParameterValue=Recorded)
    prefix = install / "dpcr_ros"
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"{prefix}{os.pathsep}{os.environ.get('AMENT_PREFIX_PATH', '')}")
    namespace: dict = {}
    launch_file = prefix / "share" / "dpcr_ros" / "launch" / "verifier.launch.py"
    exec(compile(launch_file.read_text(), str(launch_file), "exec"), namespace)  # noqa: S102 - our own file
    actions = namespace["generate_launch_description"]().args[0]
    node = next(action for action in actions if "executable" in action.kwargs)
    assert node.kwargs["package"] == "dpcr_ros" and node.kwargs["executable"] == "verifier_node"
    assert (prefix / "lib" / "dpcr_ros" / node.kwargs["executable"]).is_file()
    params_default = next(action.kwargs["default_value"] for action in actions if action.args == ("params_file",))
    assert Path(params_default) == prefix / "share" / "dpcr_ros" / "config" / "verifier.yaml"
    declared = yaml.safe_load(Path(params_default).read_text())["/**"]["ros__parameters"]
    names = set(PARAMETERS)

    def flat(values, stem=""):
        for key, value in values.items():
            yield from flat(value, f"{stem}{key}.") if isinstance(value, dict) else [f"{stem}{key}"]

    assert set(flat(declared)) <= names


def _site_packages(prefix: Path) -> Path:
    return next((prefix / "lib").glob("python3*/site-packages"))


def test_installed_verifier_node_starts_and_answers(install):
    prefix = install / "dpcr_ros"
    env = dict(os.environ, PYTHONPATH=f"{_site_packages(prefix)}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
               AMENT_PREFIX_PATH=f"{prefix}{os.pathsep}{os.environ.get('AMENT_PREFIX_PATH', '')}",
               ROS_DOMAIN_ID=str(random.randint(200, 230)), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    # The installed copy of the package is the one imported, not the checkout.
    # (cwd outside the checkout: "python -c" puts the working directory first on sys.path)
    where = subprocess.run([sys.executable, "-c", "import dpcr_ros; print(dpcr_ros.__file__)"], env=env,
                           cwd=install, capture_output=True, text=True, check=True).stdout.strip()
    assert where.startswith(str(prefix)), where
    node = subprocess.Popen([str(prefix / "lib" / "dpcr_ros" / "verifier_node"), "--ros-args", "--params-file",
                             str(prefix / "share" / "dpcr_ros" / "config" / "verifier.yaml"),
                             "-p", "scorer:=chamfer", "-p", "accept_threshold:=-0.02", "-r", "__ns:=/colcon"],
                            env=env, cwd=install, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        probe = subprocess.run([sys.executable, str(ROOT / "test" / "probe_process.py"), "--namespace", "colcon",
                                "--timeout", "40"], env=env, cwd=install, capture_output=True, text=True,
                               timeout=200)
    finally:
        node.send_signal(2)
        try:
            output, _ = node.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            node.kill()
            output, _ = node.communicate()
    assert probe.returncode == 0, probe.stderr[-2000:]
    result = json.loads(probe.stdout.strip().splitlines()[-1])
    assert result["discovered"] and result["answered"] == 1, output[-3000:]
    re_deg, te_m = result["errors"][0]
    assert re_deg < 0.5 and te_m < 0.005
    assert "ready: scorer chamfer" in output
