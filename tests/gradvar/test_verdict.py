"""The Sec. 3.3 rules of the verdict (gradvar.measure.verdict.sec33) and the sentence each case
gets.

Pins: a non-significant or undetermined learned comparison leaves the claim open (it is not a
negative finding); the explanation is judged only where the claim holds, fails when exact
critics do not make SHPG lower or make it lower only per episode (the cross term, not the
state-sampling term the explanation rests on), and stays open when the oracle comparison is
undetermined or favours SHPG per transition (which exact critics forbid).
"""

import pytest

from gradvar.measure.verdict import SEC33_SENTENCES, sec33

SIDES = ("shpg", "hopg", "tie", "undetermined", None)


@pytest.mark.parametrize(
    ("learned", "oracle", "claim", "explanation"),
    [
        ("shpg", "hopg", True, False),
        ("shpg", "tie", True, False),
        ("shpg", "shpg", True, False),
        ("shpg", "undetermined", True, None),
        ("shpg", None, True, None),
        ("hopg", "hopg", False, None),
        ("hopg", "tie", False, None),
        ("tie", "hopg", None, None),
        ("tie", "tie", None, None),
        ("undetermined", "hopg", None, None),
        (None, "hopg", None, None),
    ],
)
def test_sec33_rules(learned, oracle, claim, explanation):
    assert sec33(learned, oracle) == (claim, explanation)


def test_sec33_per_transition_exact_critics_cannot_favour_shpg():
    # per transition HOPG is the Rao-Blackwellised SHPG: an oracle "shpg" is a measurement
    # problem there, while per episode only the cross term allows it, which is not the
    # paper's mechanism (the state-sampling term only adds variance)
    assert sec33("shpg", "shpg", unit="transitions") == (True, None)
    assert sec33("shpg", "shpg", unit="episodes") == (True, False)


@pytest.mark.parametrize("unit", ["episodes", "transitions"])
@pytest.mark.parametrize("learned", SIDES[:4])
@pytest.mark.parametrize("oracle", SIDES)
def test_every_case_has_a_sentence_that_matches_its_flags(learned, oracle, unit):
    key = (learned, oracle) if (learned, oracle) != ("shpg", "shpg") else ("shpg", "shpg", unit)
    text = SEC33_SENTENCES.get(key, SEC33_SENTENCES[learned, None])
    claim, explanation = sec33(learned, oracle, unit=unit)
    if claim is None:
        assert "does not hold" not in text and "holds here" not in text
    if claim is False:
        assert "claim does not hold" in text
    if explanation is False:
        assert "explanation does not" in text
    if claim and explanation is None:
        assert "open" in text
    if explanation:
        assert "so does its explanation" in text


def test_an_oracle_ratio_swamped_by_its_noise_says_what_resolves_it():
    from gradvar.measure.verdict import conclusions

    nan = float("nan")
    oracle = {
        "variance_ratio_shpg_over_hopg": nan,
        "variance_ratio_lo": nan,
        "variance_ratio_hi": nan,
        "lower_variance": "undetermined",
        "noise_corrected": True,
    }
    text = conclusions(None, oracle, {}, "episodes")["statement"]
    assert "undetermined" in text and "--oracle-rollouts" in text
    # no "= nan (95% CI nan-nan)": the missing estimate is said in words
    assert "nan" not in text and "no point estimate" in text
    raw = conclusions(None, {**oracle, "noise_corrected": False}, {}, "episodes")["statement"]
    assert "--oracle-rollouts" not in raw


def test_an_unresolved_reference_names_the_setting_that_grows_it():
    from gradvar.measure.verdict import conclusions

    def warning(streamed: bool) -> str:
        meta = {
            "ref_bank_too_small": True,
            "ref_split_half_cos": 0.5,
            "reference": {"streamed": streamed, "episodes": 512, "episodes_to_resolve": 9900},
        }
        return conclusions(None, None, meta, "episodes")["statement"]

    assert "raise --ref-max-episodes or --ref-max-seconds" in warning(True)
    assert "raise --ref-episodes" in warning(False)
    assert "about 9,900 would resolve it" in warning(True)
