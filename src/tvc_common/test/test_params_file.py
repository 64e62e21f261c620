"""tvc_common.params_file: the ROS 2 parameters YAML, written then read back."""

from __future__ import annotations

import math

import pytest
import yaml

from tvc_common.errors import InvalidParameter
from tvc_common.params_file import (
    CONTROLLER_SECTION,
    PLANT_SECTION,
    load_params_file,
    write_params_file,
)

SECTIONS = {
    PLANT_SECTION: {"m1": 2416.75, "spring_rate": 8.40609e6, "attachment": "spring",
                    "gear_backlash": 0.0, "resolver_bits": 12, "gravity_spring": True,
                    "hard_stop": math.inf},
    CONTROLLER_SECTION: {"k_p": 2695.67, "period": 2.5e-4, "dff_enabled": False},
}


def test_write_then_read_back_every_value_and_type(tmp_path):
    path = tmp_path / "params.yaml"
    write_params_file(str(path), SECTIONS)
    back = load_params_file(str(path))
    assert back == SECTIONS
    for section, values in SECTIONS.items():
        for name, value in values.items():
            assert type(back[section][name]) is type(value), (section, name)
    # floats to the bit: YAML keeps repr's shortest round-trip digits
    assert back[PLANT_SECTION]["spring_rate"].hex() == (8.40609e6).hex()


def test_written_file_is_what_ros2_run_reads(tmp_path):
    """``<node>: {ros__parameters: {...}}``, the layout ``--params-file`` wants."""
    path = tmp_path / "params.yaml"
    write_params_file(str(path), SECTIONS, header="made by a test\nsecond line")
    text = path.read_text()
    assert text.startswith("# made by a test\n# second line\n")
    raw = yaml.safe_load(text)
    assert set(raw) == {PLANT_SECTION, CONTROLLER_SECTION}
    assert raw[PLANT_SECTION] == {"ros__parameters": SECTIONS[PLANT_SECTION]}


def test_leading_slash_and_empty_parameters_are_read(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("/tvc_plant_sim:\n  ros__parameters:\n    m1: 3.0\ntvc_controller: {}\n")
    assert load_params_file(str(path)) == {PLANT_SECTION: {"m1": 3.0}, CONTROLLER_SECTION: {}}


def test_overwrite_replaces_the_whole_file(tmp_path):
    path = tmp_path / "params.yaml"
    write_params_file(str(path), SECTIONS)
    write_params_file(str(path), {PLANT_SECTION: {"m1": 1.0}})
    assert load_params_file(str(path)) == {PLANT_SECTION: {"m1": 1.0}}


@pytest.mark.parametrize("content,needle", [
    (None, "cannot read"),
    ("a: [1, 2\n", "not valid YAML at line"),
    ("- just\n- a list\n", "mapping of node names"),
    ("tvc_plant_sim: 3\n", "'tvc_plant_sim' has no ros__parameters"),
    ("tvc_plant_sim:\n  ros__parameters: [1]\n", "'tvc_plant_sim' has no ros__parameters"),
    # the key misspelt: read as an empty section, the paper's values used without a word
    ("tvc_plant_sim:\n  ros_parameters:\n    m1: 2400.0\n",
     "section 'tvc_plant_sim': unknown key 'ros_parameters' (did you mean 'ros__parameters'?)"),
    ("tvc_plant_sim:\n  ros__parameters:\n    m1: 2400.0\n  extra: 1\n",
     "section 'tvc_plant_sim': unknown key 'extra'; a section holds only ros__parameters"),
    # YAML keeps the last of a key given twice without a word
    ("tvc_plant_sim:\n  ros__parameters:\n    m1: 2400.0\n    m1: 3000.0\n",
     "at line 4: key 'm1' given twice (first at line 3); keep one"),
    ("tvc_plant_sim:\n  ros__parameters: {}\ntvc_plant_sim: {}\n",
     "at line 3: key 'tvc_plant_sim' given twice"),
], ids=["missing", "bad-yaml", "list", "section-not-mapping", "parameters-not-mapping",
        "parameters-key-typo", "extra-key-in-section", "duplicated-key",
        "duplicated-section"])
def test_bad_files_are_one_line_naming_the_file(tmp_path, content, needle):
    path = tmp_path / "bad.yaml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(InvalidParameter) as err:
        load_params_file(str(path))
    msg = str(err.value)
    assert msg.startswith(str(path)) and needle in msg and "\n" not in msg, msg


def test_a_merge_key_may_override(tmp_path):
    """``<<`` is YAML's way to override on purpose: not a key given twice."""
    path = tmp_path / "p.yaml"
    path.write_text("tvc_plant_sim:\n  ros__parameters:\n    <<: {m1: 1.0, m2: 3.0}\n"
                    "    m1: 2.0\n")
    assert load_params_file(str(path)) == {PLANT_SECTION: {"m1": 2.0, "m2": 3.0}}
