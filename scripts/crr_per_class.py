"""Where small objects are lost in CRR: per-class train-view IoU after every step, and the field's
per-class novel-view IoU and loc_acc, for one config and its overrides (a computed scene).

    python scripts/crr_per_class.py configs/val.yaml [--set key=value ...] [--classes lamp,plant] [--instances]

Per class (ground-truth names): `raw` = the VLM argmax; `a` = the raw label on confident pixels
only (the rest count as missed: what steps b-c get to see); `a recall` = the share of the class's
pixels that are confident and right; `c` = step c's voted labels; `e` = assign's Y (steps d-e);
`regions` = step c's regions of the class (how many pass tau2); `field` / `loc` = evaluate's
novel-view class IoU and loc_acc (when the scene was run through evaluate). Reads the ground truth:
a diagnostic, never a stage.

`--instances` splits each listed class (default: those whose loc_acc is below 1) into its objects:
the class's ground-truth pixels of every view lifted with the depth maps, in 3D cells of
`--cell` metres, 26-connected. Per object: where it is, how many training views see it and how
large, the share of its training pixels the raw VLM and CRR (step e) call the class, and in which
test views evaluate's localisation trial finds it.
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
    ap.add_argument("--instances", action="store_true", help="split each class into its 3D objects (see above)")
    ap.add_argument("--cell", type=float, default=0.3, help="3D cell (metres) that links a class's pixels into objects")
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
    if args.instances:
        split = [n for n in gt_names if (n in want if args.classes else (loc.get(n) is not None and loc[n] < 1.0))]
        out["instances"] = instances(args.config, ov, o, names, gt_names, lookup, split, args.cell)
    from stages.evaluate import train_view_miou

    crr = train_view_miou(ingest, o["assign"]["labels"], names, gt_names)
    print(json.dumps({"train_view_crr_miou": crr, **{k: ev.get(k) for k in ("miou", "loc_acc", "relevancy_miou")}}))
    return out


def instances(config, ov, o, names, gt_names, lookup, classes, cell) -> dict:
    """Per object of each class (see the module docstring); prints a table, returns it."""
    import cv2
    from scipy import ndimage

    from backends.voxels import voxel_coords
    from geometry.cameras import backproject
    from pipeline import api
    from stages.evaluate import LERF_FILTER_FRACTION, _fit, filter_side, peak_in_object

    ingest, feats, assign = o["ingest"], o["features"], o["assign"]
    depth = api.open_latest(config, "depth", ov)
    try:
        render = api.open_latest(config, "render", ov)
        filter_px = filter_side(float(api.open_latest(config, "evaluate", ov).params.get("loc_filter", LERF_FILTER_FRACTION)),
                                tuple(render["relevancy"].shape))
    except Exception:  # noqa: BLE001 - not rendered
        render = None
    K, c2w = ingest.np("K"), ingest.np("c2w")
    train, test = [int(v) for v in ingest.np("train")], [int(v) for v in ingest.np("test")]
    result = {}
    print(f"\n{'object':<14} {'centre (m)':<22} {'train views':>11} {'px/view':>8} {'raw':>6} {'e':>6}  test views (loc hit)")
    for name in classes:
        g = gt_names.index(name)
        cls = [i for i, m in enumerate(names) if lookup[i] == g]
        per_view = {}
        for v in train + test:
            obj = np.asarray(ingest["labels"][v]) == g
            d = np.asarray(depth["depth"][v], np.float64)
            if obj.any():
                pts = backproject(np.where(obj, d, np.nan), K[v], c2w[v]).reshape(-1, 3)
                keep = np.isfinite(pts).all(axis=1)
                per_view[v] = (pts, keep)
        if not per_view:
            continue
        allc = np.concatenate([voxel_coords(p[k], cell) for p, k in per_view.values()])
        lo = allc.min(axis=0)
        grid = np.zeros(tuple(allc.max(axis=0) - lo + 1), bool)
        grid[tuple((allc - lo).T)] = True
        comp, n = ndimage.label(grid, structure=np.ones((3, 3, 3)))
        rows = {j: {"views": [], "px": 0, "raw": 0, "e": 0, "centre": [], "test": []} for j in range(1, n + 1)}
        for v, (pts, _) in per_view.items():
            obj = np.asarray(ingest["labels"][v]) == g
            ids = np.zeros(obj.shape, np.int64).reshape(-1)
            flat = pts.reshape(obj.shape + (3,))
            sel = obj & np.isfinite(flat).all(axis=-1)
            ids[np.flatnonzero(sel.reshape(-1))] = comp[tuple((voxel_coords(flat[sel], cell) - lo).T)]
            ids = ids.reshape(obj.shape)
            raw = _fit(np.asarray(feats["labels"][v]).astype(np.int16), obj.shape, cv2.INTER_NEAREST)
            crr = np.asarray(assign["labels"][v])
            for j in np.unique(ids[ids > 0]):
                m = ids == j
                r = rows[int(j)]
                r["centre"].append(flat[m].mean(axis=0))
                if v in train:
                    r["views"].append(v)
                    r["px"] += int(m.sum())
                    r["raw"] += int(np.isin(raw[m], cls).sum())
                    r["e"] += int(np.isin(crr[m], cls).sum())
                elif render is not None:
                    t = test.index(v)
                    rel = np.asarray(render["relevancy"][t], np.float32)
                    objt = _fit(m.astype(np.uint8), rel.shape[1:], cv2.INTER_NEAREST) > 0
                    hit = any(peak_in_object(rel[c], objt, filter_px) for c in cls)  # the peak on this object
                    r["test"].append((v, int(m.sum()), hit))
        result[name] = []
        for j, r in sorted(rows.items(), key=lambda kv: -kv[1]["px"]):
            if not r["views"] and not r["test"]:
                continue
            centre = np.mean(r["centre"], axis=0)
            px = r["px"] / max(len(r["views"]), 1)
            raw_s, e_s = r["raw"] / max(r["px"], 1), r["e"] / max(r["px"], 1)
            tests = " ".join(f"{v}({p} px {'hit' if h else 'miss'})" for v, p, h in r["test"]) or "-"
            print(f"{name + ' ' + str(j):<14} {np.array2string(centre, precision=2):<22} {len(r['views']):>11} {px:8.0f} "
                  f"{raw_s:6.3f} {e_s:6.3f}  {tests}")
            result[name].append({"centre": centre.tolist(), "train_views": r["views"], "px_per_view": px,
                                 "raw": raw_s, "e": e_s, "test": r["test"]})
    return result


if __name__ == "__main__":
    main()
