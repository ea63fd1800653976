"""Which learned scores a ranker reads: ``scorer`` the scorer's, ``value`` the critic's, ``auto``
the scorer's when the model has both; a ranker without its scores is a one-line error."""

from __future__ import annotations

import pytest
import torch

from rfmpose.errors import UserError
from rfmpose.inference.pipeline import build_ranker, learned_scores, rank_candidates, score_source


def _candidates(scorer=True, critic=True):
    c = {"R": torch.eye(3).expand(2, 4, 3, 3), "t": torch.zeros(2, 4, 3)}
    if scorer:
        c.update(s_rot=torch.full((2, 4), 1.0), s_trans=torch.full((2, 4), 2.0))
    if critic:
        c.update(v_rot=torch.full((2, 4), 3.0), v_trans=torch.full((2, 4), 4.0))
    return c


@pytest.mark.parametrize(("ranker", "scorer", "critic", "expected"), [
    ("auto", True, True, (1.0, 2.0)), ("auto", False, True, (3.0, 4.0)), ("auto", False, False, None),
    ("scorer", True, True, (1.0, 2.0)), ("value", True, True, (3.0, 4.0)), ("box_fit", True, True, None), ("none", True, True, None),
])
def test_the_scores_each_ranker_reads(ranker, scorer, critic, expected):
    rot, trans = learned_scores(build_ranker(ranker), _candidates(scorer, critic))
    if expected is None:
        assert rot is None and trans is None
    else:
        assert (float(rot[0, 0]), float(trans[0, 0])) == expected


def test_the_scorer_ranker_without_a_scorer_names_the_stage():
    ranker, c = build_ranker("scorer"), _candidates(scorer=False)
    assert learned_scores(ranker, c) == (None, None)
    with pytest.raises(UserError, match="stage=scorer"):
        rank_candidates(c["R"], c["t"], ranker, 0.5, *learned_scores(ranker, c))


def test_auto_says_what_it_ranks_by():
    class Model:
        critic = scorer = size = None

    m, auto = Model(), build_ranker("auto")
    assert score_source(auto, m) is None
    m.size = object()
    assert score_source(auto, m) == "box_fit"
    m.critic = object()
    assert score_source(auto, m) == "value"
    m.scorer = object()
    assert score_source(auto, m) == "scorer"
    assert score_source(build_ranker("oracle"), m) == "ground_truth"
    assert score_source(build_ranker("random"), m) is None
