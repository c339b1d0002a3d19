"""verifier_node's parameter schema: one source for the declared parameters, the documentation table and the
shipped YAML."""

import re
from pathlib import Path

import yaml

from dpcr_ros.ros.parameters import PARAMETERS, markdown_table

ROOT = Path(__file__).resolve().parents[1]


def test_the_documented_parameter_table_is_the_one_the_schema_generates():
    docs = (ROOT / "docs" / "ROS_INTERFACE.md").read_text()
    assert markdown_table() in docs, "docs/ROS_INTERFACE.md: regenerate the table with python -m dpcr_ros.ros.parameters"


def test_the_shipped_yaml_sets_only_declared_parameters_with_their_defaults():
    def flatten(values: dict, prefix: str = "") -> dict:
        flat = {}
        for key, value in values.items():
            if isinstance(value, dict):
                flat.update(flatten(value, f"{prefix}{key}."))
            else:
                flat[f"{prefix}{key}"] = value
        return flat

    shipped = flatten(yaml.safe_load((ROOT / "config" / "verifier.yaml").read_text())["/**"]["ros__parameters"])
    assert set(shipped) <= set(PARAMETERS), sorted(set(shipped) - set(PARAMETERS))
    for name, value in shipped.items():
        assert value == PARAMETERS[name][0], f"{name}: config/verifier.yaml has {value!r}, the node's default is " \
                                             f"{PARAMETERS[name][0]!r}"


def test_every_parameter_has_a_description_of_a_sentence_or_more():
    for name, (_, description, _, _) in PARAMETERS.items():
        assert len(re.findall(r"\w+", description)) >= 4, name
