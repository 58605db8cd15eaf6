"""Mapping: the training buffer (with ACE's augmentations), the reprojection loss, the trainer."""
