"""Property-based checks: any YAML or JSON thrown at the readers ends in a
one-line MvtrackError or a valid result, never another exception."""

import json

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mvtrack.body import parse_body
from mvtrack.errors import MvtrackError
from mvtrack.posefile import parse_pose_line
from mvtrack.rig import parse_rig

from test_rig import GOOD

scalars = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=5))
values = st.recursive(scalars, lambda c: st.one_of(st.lists(c, max_size=4),
                                                   st.dictionaries(st.text(max_size=6), c, max_size=4)),
                      max_leaves=12)


def _mutate(doc, path, value):
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return doc


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(value=values, which=st.sampled_from([("fps",), ("layout", "kind"), ("layout", "tiles"),
                                            ("cameras", "cam1", "K"), ("cameras", "cam2", "size"),
                                            ("cameras", "cam3", "R_world_cam"), ("cameras", "cam4", "dist"),
                                            ("cameras", "cam1"), ("cameras",)]))
def test_rig_reader_never_crashes(value, which):
    import yaml

    doc = _mutate(yaml.safe_load(GOOD), list(which), value)
    text = yaml.safe_dump(doc)
    try:
        parse_rig(text)
    except MvtrackError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("rig.yaml: ")


@settings(max_examples=100, deadline=None)
@given(text=st.text(max_size=200))
def test_rig_reader_random_text(text):
    try:
        parse_rig(text)
    except MvtrackError as exc:
        assert "\n" not in str(exc)


@settings(max_examples=150, deadline=None)
@given(value=values)
def test_pose_reader_never_crashes(value):
    line = json.dumps({"frame": 0, "parts": {"abdomen": {"R_world_part": value, "t_world_part": value}}})
    for text in (line, json.dumps(value), line[: len(line) // 2]):
        try:
            parse_pose_line(text, "p.jsonl", 1)
        except MvtrackError as exc:
            assert "\n" not in str(exc) and str(exc).startswith("p.jsonl: line 1: ")


@settings(max_examples=60, deadline=None)
@given(value=values, key=st.sampled_from(["parent", "joint", "dof", "shape", "markers"]))
def test_body_reader_never_crashes(value, key):
    import yaml

    doc = {"name": "m", "parts": {"abdomen": {"parent": None, "joint": [0, 0, 1], "dof": ["tx"],
                                              "shape": {"kind": "box", "extents": [0.1, 0.1, 0.1]}},
                                  "chest": {"parent": "abdomen", "joint": [0, 0, 0.1], "dof": ["rx"],
                                            "shape": {"kind": "box", "extents": [0.1, 0.1, 0.1]}}}}
    doc["parts"]["chest"][key] = value
    try:
        parse_body(yaml.safe_dump(doc))
    except MvtrackError as exc:
        assert "\n" not in str(exc)
