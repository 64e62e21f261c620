"""The topic tables of README.md and docs/topics.md against the contract (tvc_common.contract):
every topic (the run's, TOPICS, and the nodes' status topic, STATUS_TOPICS), type, QoS profile,
signal, field and unit, both ways."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Dict, List

import pytest

from tvc_common.contract import (
    DEFAULT_MAPPING,
    QOS_PROFILES,
    SIGNAL_UNITS,
    STATUS_TOPICS,
    TOPICS,
)

ROOT = Path(__file__).resolve().parents[1]
DOCS = {"README.md": ROOT / "README.md", "docs/topics.md": ROOT / "docs" / "topics.md"}


def topic_rows(text: str) -> Dict[str, Dict[str, str]]:
    """The table whose header starts ``| topic | type | field | signal | unit | QoS``:
    topic -> {column: text}; continuation rows (empty topic cell) are joined to the row above.
    """
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines)
                 if re.match(r"\|\s*topic\s*\|\s*type\s*\|\s*field\s*\|\s*signal\s*\|", line))
    header = [c.strip() for c in lines[start].strip().strip("|").split("|")]
    rows: Dict[str, Dict[str, str]] = {}
    last = None
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]
        row = dict(zip(header, cells))
        if row["topic"]:
            last = row["topic"].strip("`")
            rows[last] = row
        else:
            for k, v in row.items():
                rows[last][k] = f"{rows[last][k]} {v}".strip()
    return rows


def signals_of(topic: str) -> List[str]:
    return [s for s, (t, _) in DEFAULT_MAPPING.items() if t == topic]


@pytest.fixture(params=list(DOCS), ids=list(DOCS))
def doc_rows(request):
    return topic_rows(DOCS[request.param].read_text())


def test_every_contract_topic_has_one_row_and_no_other(doc_rows):
    assert set(doc_rows) == set(TOPICS) | set(STATUS_TOPICS)


def test_types_and_qos_are_the_contracts(doc_rows):
    for topic, spec in {**TOPICS, **STATUS_TOPICS}.items():
        row = doc_rows[topic]
        assert row["type"] == spec.msgtype.replace("/msg/", "/"), topic
        assert row["QoS"].split()[0] == spec.qos, topic


def test_every_signal_is_in_its_topics_row_with_field_and_unit(doc_rows):
    for signal, (topic, field) in DEFAULT_MAPPING.items():
        row = doc_rows[topic]
        assert f"`{field}`" in row["field"], (signal, field)
        assert re.search(rf"\b{signal}\b", row["signal"]), (signal, topic)
        assert SIGNAL_UNITS[signal] in row["unit"].split(", ") + row["unit"].split(), signal


def test_qos_sentence_of_the_readme_is_the_contracts():
    text = DOCS["README.md"].read_text()
    for name, (reliable, transient_local, depth) in QOS_PROFILES.items():
        words = ("reliable" if reliable else "best effort") + ", " + \
            ("transient local" if transient_local else "volatile")
        assert re.search(rf"{name} = {words}(, keep last {depth})?", text), name


def test_the_parser_sees_a_wrong_row():
    """Negative control: a table with a wrong type and a missing topic fails the checks."""
    text = DOCS["README.md"].read_text()
    broken = text.replace("| `/tvc/hammer` | geometry_msgs/WrenchStamped",
                          "| `/tvc/hammer` | geometry_msgs/Vector3Stamped")
    broken = "\n".join(line for line in broken.splitlines()
                       if not line.startswith("| `/clock`"))
    rows = topic_rows(broken)
    assert "/clock" not in rows
    assert rows["/tvc/hammer"]["type"] != TOPICS["/tvc/hammer"].msgtype.replace("/msg/", "/")
