"""The shipped checkpoints describe themselves (shipping.py): no machine path, no optimiser state, their version,
steps, data sources with licences, the weights' terms and their own accept threshold (the SLAM gate's models: one
per drive kind); the model card's table is the one they give."""

from pathlib import Path

import pytest

import dpcr_ros
from dpcr_ros.checkpoint import SHIPPED_MODELS, default_model_path, read_checkpoint
from dpcr_ros.shipping import card_table

CARD = Path(dpcr_ros.__file__).resolve().parent / "weights" / "MODEL_CARD.md"


def _strings(value, where=""):
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _strings(item, f"{where}/{key}")
    elif isinstance(value, (list, tuple)):
        for k, item in enumerate(value):
            yield from _strings(item, f"{where}[{k}]")
    elif isinstance(value, str):
        yield where, value


@pytest.mark.parametrize("preset", list(SHIPPED_MODELS))
def test_a_shipped_checkpoint_describes_itself_and_holds_no_machine_path(preset):
    payload = read_checkpoint(default_model_path(preset))
    described = {key: value for key, value in payload.items() if key != "state_dict"}
    machine = [(where, text) for where, text in _strings(described)
               if text.startswith("/") or ":/" in text and not text.startswith(("http", "see "))]
    assert not machine, machine[:3]
    assert "extra" not in payload  # no optimiser state in a released file
    assert payload["model_version"] and payload["training_steps"] > 0 and payload["weights_terms"]
    assert payload["data_sources"] and all(row["licence"] for row in payload["data_sources"])
    if preset.startswith("local_map"):  # the SLAM gate's: thresholds per drive kind, fitted on KISS-SLAM's maps
        assert payload["local_map_accept_threshold"]
        assert payload["local_map_accept_threshold_fitted_on"]["drives"]
    else:  # the node's: its own accept threshold on single scans, with the calibration and data that fitted it
        assert payload.get("accept_threshold") is not None and "calibration" in payload
        assert payload["accept_threshold_fitted_on"]["sources"]


def test_the_model_card_table_is_the_one_the_shipped_checkpoints_give():
    assert card_table() in CARD.read_text(), "regenerate it: python -m dpcr_ros.shipping card"
