"""Where small objects are lost in CRR: per-class train-view IoU after every step, and the field's
per-class novel-view IoU and loc_acc, for one config and its overrides (a computed scene).

    python scripts/crr_per_class.py configs/val.yaml [--set key=value ...] [--classes lamp,plant]

Per class (ground-truth names): `raw` = the VLM argmax; `a` = the raw label on confident pixels
only (the rest count as missed: what steps b-c get to see); `a recall` = the share of the class's
pixels that are confident and right; `c` = step c's voted labels; `e` = assign's Y (steps d-e);
`regions` = step c's regions of the class (how many pass tau2); `field` / `loc` = evaluate's
novel-view class IoU and loc_acc (when the scene was run through evaluate). Reads the ground truth:
a diagnostic, never a stage.
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def class_ious(ingest, labels, lookup, C, views, mask=None):
    from protocols.metrics import confusion_matrix, scores_from_confusion
    from stages.evaluate import _upsample

    conf = np.zeros((C, C), np.int64)
    missed = np.zeros(C, np.int64)
    for v in views:
        gt = np.asarray(ingest["labels"][int(v)], np.int64)
        pred = _upsample(np.asarray(labels[int(v)], np.int64), gt.shape)
        if mask is not None:
            pred = np.where(_upsample(np.asarray(mask[int(v)]), gt.shape), pred, -1)
        valid = (pred >= 0) & (pred < len(lookup))
        pred_gt = np.where(valid, lookup[np.clip(pred, 0, len(lookup) - 1)], -1)
        c, m = confusion_matrix(gt, pred_gt, C)
        conf += c
        missed += m
    s = scores_from_confusion(conf, missed)
    return s.class_iou, s.class_acc, s.present


def main(argv=None) -> dict:
    from pipeline import api
    from stages.evaluate import prediction_to_gt_index

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--classes", default="")
    ap.add_argument("--run", action="store_true", help="run the scene through evaluate first")
    args = ap.parse_args(argv)
    ov = args.overrides
    if args.run:
        api.run(args.config, ov, until="evaluate", progress=False)
    o = {s: api.open_latest(args.config, s, ov) for s in ("ingest", "features", "confidence", "vote", "assign")}
    ingest, feats = o["ingest"], o["features"]
    names, gt_names = list(feats.strings("class_names")), list(ingest.strings("class_names"))
    lookup = prediction_to_gt_index(names, gt_names)
    C = len(gt_names)
    train = [int(v) for v in ingest.np("train")]
    rows = {
        "raw": class_ious(ingest, feats["labels"], lookup, C, train),
        "a": class_ious(ingest, feats["labels"], lookup, C, train, o["confidence"]["confident"]),
        "c": class_ious(ingest, o["vote"]["voted_labels"], lookup, C, train),
        "e": class_ious(ingest, o["assign"]["labels"], lookup, C, train),
    }
    rl = o["vote"].np("region_label")
    rc = o["vote"].np("region_confidence")
    tau2 = float(o["assign"].attrs.get("tau2", 0.6))
    try:
        eva = api.open_latest(args.config, "evaluate", ov)
        ev = eva.attrs
        field = dict(zip(eva.strings("class_names"), (float(x) for x in eva.np("class_iou"))))
    except Exception:  # noqa: BLE001 - not run through evaluate
        ev, field = {}, {}
    loc = ev.get("class_loc_acc", {})
    want = [c.strip() for c in args.classes.split(",") if c.strip()] or gt_names
    out = {}
    print(f"{'class':<12} {'raw':>6} {'a':>6} {'a rec':>6} {'c':>6} {'e':>6} {'regions':>9} {'field':>6} {'loc':>5}")
    for ci, n in enumerate(gt_names):
        if n not in want or not rows["raw"][2][ci]:
            continue
        k = [i for i, m in enumerate(names) if lookup[i] == ci]
        nreg = int(np.isin(rl, k).sum())
        nkept = int((np.isin(rl, k) & (rc > tau2)).sum())
        r = {s: float(rows[s][0][ci]) for s in rows}
        r["a_recall"] = float(rows["a"][1][ci])
        r.update(regions=nreg, regions_kept=nkept, field=field.get(n), loc=loc.get(n))
        out[n] = r
        f = "—" if r["field"] is None else f"{r['field']:.3f}"
        lc = "—" if r["loc"] is None else f"{r['loc']:.2f}"
        print(f"{n:<12} {r['raw']:6.3f} {r['a']:6.3f} {r['a_recall']:6.3f} {r['c']:6.3f} {r['e']:6.3f} "
              f"{nkept:>4}/{nreg:<4} {f:>6} {lc:>5}")
    from stages.evaluate import train_view_miou

    crr = train_view_miou(ingest, o["assign"]["labels"], names, gt_names)
    print(json.dumps({"train_view_crr_miou": crr, **{k: ev.get(k) for k in ("miou", "loc_acc", "relevancy_miou")}}))
    return out


if __name__ == "__main__":
    main()
