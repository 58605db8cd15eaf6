"""Localization: encoder -> expert -> 2D-3D matches -> LO-RANSAC PnP -> pose, inliers, status."""
