import math

import pytest

from apps import study


def test_interval_is_the_student_t_interval():
    mean, lo, hi = study.interval([0.1, 0.2, 0.3])
    # sd 0.1, n 3, t(0.975, 2) = 4.303
    assert mean == pytest.approx(0.2) and hi - mean == pytest.approx(4.3027 * 0.1 / math.sqrt(3), rel=1e-3)
    assert lo == pytest.approx(2 * mean - hi)
    m, lo1, hi1 = study.interval([0.5])
    assert m == 0.5 and math.isnan(lo1) and math.isnan(hi1)


def test_verdicts_follow_the_interval_of_paired_differences():
    assert study.verdict([0.2, 0.21, 0.19, 0.2]) == "holds"
    assert study.verdict([-0.2, -0.21, -0.19]) == "does not hold"
    assert study.verdict([0.3, -0.3, 0.1]) == "undecided"
    assert study.verdict([0.5]) == "undecided"  # one scene decides nothing
    assert study.verdict([0.15, 0.16, 0.14], margin=0.10) == "holds"
    assert study.verdict([0.05, 0.06, 0.04], margin=0.10) == "does not hold"


def test_claims_from_cells():
    def cells(values):
        return {s: study.Cell(s, "ok", values=dict(v)) for s, v in values.items()}

    seeds = [1, 2, 3]
    full = {s: {"miou": 0.6 + 0.01 * s, "miou_2d_raw": 0.3, "miou_2d_crr": 0.5} for s in seeds}
    wo = {s: {"miou": 0.3 + 0.01 * s, "miou_2d_raw": 0.3, "miou_2d_crr": 0.3} for s in seeds}
    c = {study.FULL: cells(full), "w/o CRR": cells(wo)}
    by = {x["claim"]: x for x in study.claims(c, seeds)}
    assert by["CRR lifts 2D mIoU by at least 0.10 (train views: CRR labels - raw VLM labels)"]["verdict"] == "holds"
    assert by["Table 5: full econSG > w/o CRR (3D novel-view mIoU)"]["verdict"] == "holds"
    assert by["full econSG above w/o CRR with non-overlapping 95 % intervals"]["verdict"] == "holds"
    assert by["econSG >= LangSplat-like (3D mIoU)"]["verdict"] == "undecided"  # no such cells
    assert by["econSG >= LangSplat-like (3D mIoU)"]["scenes"] == 0


def test_rows_use_known_knobs_and_distinct_variants():
    assert all(k in study.KNOBS for r in study.ROWS for k in r.knobs)
    assert len({study.variant(r) for r in study.ROWS}) == len(study.ROWS)
    assert study.ROWS[0].name == study.FULL and study.ROWS[0].knobs == ()


def test_equal_budget_claim_compares_the_budget_row_with_langsplat_like():
    seeds = [1, 2, 3]
    def cells(miou, train_s):
        return {s: study.Cell(s, "ok", values={"miou": miou + 0.01 * s, "train_s": train_s}) for s in seeds}
    c = {study.FULL: cells(0.3, 8.0), study.LANGSPLAT: cells(0.5, 29.0), study.EQUAL_BUDGET: cells(0.55, 28.0)}
    by = {x["claim"]: x for x in study.claims(c, seeds)}
    eq = by["econSG at the LangSplat-like row's budget >= LangSplat-like (3D mIoU)"]
    assert eq["verdict"] == "holds" and eq["mean_diff"] == pytest.approx(0.05)
    assert "28.0 vs 29.0" in eq["note"]
    assert by["econSG >= LangSplat-like (3D mIoU)"]["verdict"] == "does not hold"
    assert any(r.name == study.EQUAL_BUDGET and r.table == "budget" for r in study.ROWS)
