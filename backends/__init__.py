"""Plug-in model back-ends: text encoders, 2D VLM feature extractors, region prompters.

- text.py: `MiniLMTextEncoder` (default, offline), `CLIPTextEncoder`, `check_vocabulary`
- vlm_simulated.py: `SimulatedVLM`, `simulate_view` (features from ground-truth labels + corruptions)
- vlm_clip.py: `MaskCLIPFeatures` (dense MaskCLIP features from a local CLIP checkpoint)
- vlm_precomputed.py: `PrecomputedFeatures` (per-frame .npy / .npz files)
- scoring.py: `classify` (argmax label and max-softmax confidence against T)
- prompters/: `GrabCutPrompter` (default), `SamPrompter` (local SAM checkpoint): box -> mask
- voxels.py: the sparse voxel grid of CRR steps b/c (packed int64 keys, sorted-key lookup)
"""
