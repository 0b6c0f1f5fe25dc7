"""The registry of the tables' methods: one spec per method, asked instead of method names."""

import pytest

from torchrl_test.methods import LEARNED_METHODS, METHODS, MethodSpec, get_method


def test_the_tables_rows_in_order_and_their_labels():
    assert list(METHODS) == ["bc_gsa", "lstm_gmm", "filtered_bc", "test_wo_stm", "test_wo_tepo", "test_wo_relabel",
                             "test", "heuristic"]
    assert [s.label for s in METHODS.values()] == ["BC+GSA", "LSTM+GMM", "Filtered BC (top 10%)", "TEST w/o STM",
                                                   "TEST w/o TEPO", "TEST w/o relabeling", "TEST (Ours)",
                                                   "Heuristic Policy"]
    assert all(name == spec.name for name, spec in METHODS.items())
    assert LEARNED_METHODS == ("bc_gsa", "lstm_gmm", "filtered_bc", "test_wo_stm", "test_wo_tepo", "test_wo_relabel",
                               "test")
    assert not METHODS["heuristic"].learned and METHODS["heuristic"].build is None


def test_what_each_method_reads_and_deploys_as():
    all_modalities = ["proprio", "vision", "tactile"]
    assert get_method("test_wo_tepo").modalities(all_modalities) == ["proprio", "vision"]
    for name in ("test", "test_wo_stm", "lstm_gmm", "bc_gsa"):
        assert get_method(name).modalities(all_modalities) == all_modalities, name
    # the TEST variants with a skill transition model switch by it and read the skill; the others
    # follow the chain and never see a skill label
    for name in ("test", "test_wo_tepo", "test_wo_relabel"):
        assert get_method(name).policy_kwargs == {"skill_source": "stm", "condition_on_skill": True, "hold_return": False}
    assert get_method("test_wo_stm").policy_kwargs == {"skill_source": "chain", "condition_on_skill": False,
                                                       "hold_return": False}
    # the behaviour-cloning methods never read a return: theirs is held at R_0 = 0
    for name in ("lstm_gmm", "bc_gsa"):
        assert get_method(name).policy_kwargs == {"skill_source": "chain", "condition_on_skill": False,
                                                  "hold_return": True}
    assert get_method("filtered_bc").policy_kwargs == {"skill_source": "stm", "condition_on_skill": True,
                                                       "hold_return": True}
    # relabeling reaches only the methods that read the reward-to-go; filtered BC keeps the top segments
    assert [n for n in LEARNED_METHODS if get_method(n).relabel] == ["test_wo_stm", "test_wo_tepo", "test"]
    assert get_method("filtered_bc").top_segments == 0.1 and get_method("test").top_segments is None
    # "skill" keeps the pick in the world's frame: it needs each step's skill, so a method without
    # skills reads the hole's frame at every step; the other frames are read as asked
    for name in LEARNED_METHODS:
        spec = get_method(name)
        assert spec.frame("skill") == ("skill" if spec.skill_conditioned else "hole"), name
        assert spec.frame("hole") == "hole" and spec.frame("world") == "world"
    with pytest.raises(ValueError, match="frame must be one of"):
        get_method("test").frame("tool")
    assert get_method("bc_gsa").fit is not None  # its k-means abstraction
    assert all(get_method(m).fit is None for m in LEARNED_METHODS if m != "bc_gsa")


def test_get_method_takes_a_name_or_a_spec_and_lists_the_known_ones():
    spec = METHODS["lstm_gmm"]
    assert get_method("lstm_gmm") is spec and get_method(spec) is spec
    other = MethodSpec("mine", "Mine")
    assert get_method(other) is other
    with pytest.raises(ValueError, match=r"unknown method 'dreamer'; known methods: \['bc_gsa'"):
        get_method("dreamer")
