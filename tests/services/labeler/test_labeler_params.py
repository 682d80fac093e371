"""services/labeler/params.py: the request parameters every path (bus, web page, API) reads the same way."""

from __future__ import annotations

import pytest

from services.labeler.params import ListQuery, float_param, int_param, need
from services.labeler.store import LabelerError


def test_list_query_from_text_parameters_normalises_and_defaults():
    q = ListQuery.from_params({"video": "", "filter": "gp", "offset": "20", "limit": ""}, limit=60)
    assert q == ListQuery(None, "gp", None, "ingest", 20, 60)
    assert ListQuery.from_params({}) == ListQuery()
    assert q.params() == {
        "video": None,
        "filter": "gp",
        "label": None,
        "order": "ingest",
        "offset": 20,
        "limit": 60,
    }


@pytest.mark.parametrize(
    ("fields", "text"),
    [
        (
            {"filter": "nope"},
            "filter: expected one of all, unlabelled, labelled, manual, gp, uncertain, got 'nope'",
        ),
        ({"order": "random"}, "order: expected 'ingest' or 'suggest', got 'random'"),
        ({"limit": 0}, "limit/offset: need limit >= 1 and offset >= 0, got 0/0"),
        ({"offset": -1}, "limit/offset: need limit >= 1 and offset >= 0, got 100/-1"),
    ],
)
def test_a_bad_list_query_is_refused_by_field(fields, text):
    with pytest.raises(LabelerError) as e:
        ListQuery(**fields)
    assert str(e.value) == text


def test_text_values_are_parsed_or_refused_by_name():
    p = {"n": "3", "tau": "0.5", "bad": "x", "empty": ""}
    assert int_param(p, "n") == 3 and float_param(p, "tau") == 0.5
    assert int_param(p, "empty", 7) == 7 and float_param(p, "missing") is None
    with pytest.raises(LabelerError, match="bad: expected an integer, got 'x'"):
        int_param(p, "bad")
    with pytest.raises(LabelerError, match="bad: expected a number, got 'x'"):
        float_param(p, "bad")
    with pytest.raises(LabelerError, match="video: missing parameter"):
        need(p, "n", "video")
    with pytest.raises(LabelerError, match="limit: expected an integer, got 'ten'"):
        ListQuery.from_params({"limit": "ten"})
