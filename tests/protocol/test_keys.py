import re

import pytest

from protocol.keys import KEY_TABLE, Keys
from tests.conftest import REPO


def test_every_key_is_built_from_the_prefix() -> None:
    keys = Keys("lab7")
    for spec in KEY_TABLE:
        if "<" in spec.suffix:  # one key per service
            continue
        assert getattr(keys, spec.name) == f"lab7/{spec.suffix}"
        assert keys.name_of(f"lab7/{spec.suffix}") == spec.name
    assert keys.alive("analysis") == "lab7/alive/analysis"
    assert keys.config("world") == "lab7/config/world"
    assert keys.with_prefix("lab7/head/record", "fixlab-replay") == "fixlab-replay/head/record"
    assert keys.service_of_alive_key("lab7/alive/world") == "world"
    assert keys.all == "lab7/**"


def test_design_contract_keys() -> None:
    keys = Keys()
    assert keys.analysis_bounds == "fixlab/analysis/bounds"
    assert keys.analysis_zoom == "fixlab/analysis/zoom"
    assert keys.analysis_model == "fixlab/analysis/model"
    assert keys.recorder_sessions == "fixlab/recorder/sessions"
    assert keys.world_truth == "fixlab/world/truth"
    assert keys.head_record == "fixlab/head/record"
    assert keys.vision_error == "fixlab/vision/error"
    assert keys.target_pose == "fixlab/target/pose"


@pytest.mark.parametrize("prefix", ["", "/fixlab", "fixlab/", "fix*", "a/**"])
def test_bad_prefixes_are_refused(prefix: str) -> None:
    with pytest.raises(ValueError, match="prefix"):
        Keys(prefix)


def test_readme_key_table_matches_the_protocol() -> None:
    readme = (REPO / "README.md").read_text()
    rows = dict(re.findall(r"^\| `fixlab/([^`]+)` \| (\w+) \|", readme, flags=re.M))
    assert rows == {spec.suffix: spec.kind for spec in KEY_TABLE}
