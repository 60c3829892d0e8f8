"""CompactVAConfig: token counts of the paper configuration, validation, JSON round trip."""

from __future__ import annotations

import pytest

from compact_agent.model.config import VARIANTS, CompactVAConfig


def test_paper_config_token_counts() -> None:
    cfg = CompactVAConfig.paper()
    assert cfg.ratios == (1, 16, 80)
    assert cfg.memory_tokens() == 1424
    assert CompactVAConfig.paper("dense").memory_tokens() == 6400
    # Every memory variant of the ladder shares the compressed layout.
    for v in ("naive", "noplan", "compact-cont"):
        assert CompactVAConfig.paper(v).memory_tokens() == 1424


def test_small_config_layouts() -> None:
    assert CompactVAConfig.small("short").memory_layout() == [((0, 1, 2, 3), 16, 1)]
    assert CompactVAConfig.small("sparse").memory_layout() == [((0, 5, 10, 15), 16, 1)]
    ages = [a for lv in CompactVAConfig.small().memory_layout() for a in lv[0]]
    assert ages == list(range(20))


@pytest.mark.parametrize(
    ("levels", "match"),
    [
        (((4, 16), (5, 4), (10, 1)), "sum to 19"),
        (((4, 16), (5, 4), (11, 8)), "level 2: tokens_per_frame=8 > level 1"),
        (((4, 32), (5, 4), (11, 1)), "level 0: tokens_per_frame=32"),
        (((4, 16), (0, 4), (16, 1)), "level 1: n_frames=0"),
        (((4, 16), (5, 3), (11, 1)), "level 1: tokens_per_frame=3 must divide"),
        (((4, 16), (5,), (11, 1)), "level 1"),
    ],
)
def test_bad_levels_name_the_level(levels: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        CompactVAConfig.small(levels=levels)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [("variant", "big", "variant='big'"), ("d_model", 0, "d_model=0"), ("n_heads", 5, "n_heads=5"),
     ("codebook_size", -1, "codebook_size"), ("n_img", 12, "n_img=12"), ("n_local", 3, "n_local=3"),
     ("util_alpha", 1.0, "util_alpha"), ("levels", (), "levels")],
)
def test_bad_fields_raise(field: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        CompactVAConfig.small(**{field: value})


@pytest.mark.parametrize("variant", VARIANTS)
def test_json_round_trip(variant: str) -> None:
    for cfg in (CompactVAConfig.small(variant), CompactVAConfig.paper(variant)):
        back = CompactVAConfig.from_json(cfg.to_json())
        assert back == cfg
        assert back.levels == cfg.levels and isinstance(back.levels[0], tuple)


def test_from_dict_rejects_unknown_fields() -> None:
    d = CompactVAConfig.small().to_dict()
    d["d_modle"] = 3
    with pytest.raises(ValueError, match="d_modle"):
        CompactVAConfig.from_dict(d)
