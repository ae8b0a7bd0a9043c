"""The field's evaluation protocols, each reading its benchmark's published annotation format.

- `metrics`: confusion matrices, per-class IoU / accuracy, mIoU / mAcc, PSNR (shared by all).
- `lerf`: LERF-OVS localisation accuracy and mIoU (LangSplat's protocol, per-frame label JSONs).
- `ovs3d`: 3D-OVS mIoU / mAcc from its `segmentations/` folders.
- `scannet`: ScanNet's 20 OpenScene classes (via scannetv2-labels.combined.tsv), Replica's 51.
- `loc3d`: 3D localisation against oriented 3D boxes (Replica's `info_semantic.json`).
"""
