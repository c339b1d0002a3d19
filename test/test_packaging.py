"""What an install of the node needs: only what the node imports; the offline tools' needs are extras."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXTRAS = ("tqdm", "matplotlib", "rosbags", "kiss_slam", "evo", "sklearn")


def test_the_node_imports_none_of_the_offline_tools_extras():
    probe = ("import sys, dpcr_ros.ros.verifier_node, dpcr_ros.ros.verifier_lifecycle_node; "
             f"print(','.join(m for m in {EXTRAS!r} if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.strip()
    assert loaded == "", f"the node imports {loaded}"


def test_package_xml_depends_on_no_extra_and_setup_py_declares_them_as_extras():
    manifest = (ROOT / "package.xml").read_text()
    depends = re.findall(r"<exec_depend>([^<]+)</exec_depend>", manifest)
    assert not [d for d in depends if any(extra in d for extra in ("yaml", "tqdm", "matplotlib", "rosbags"))]
    setup = (ROOT / "setup.py").read_text()
    assert '"train": ["pyyaml", "tqdm", "matplotlib"]' in setup and '"bags": ["rosbags"]' in setup
