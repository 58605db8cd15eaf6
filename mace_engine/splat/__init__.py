"""Feed-forward Gaussian splats from a frozen localizer: ``head`` (the convolutional Gaussian head),
``views`` (what the localizer gives each view: features, points, pose), ``train`` (fitting the head by
rendering), ``merge`` (one scene from per-view Gaussians), ``fusion`` (each surface from the view seeing it best),
``polish`` (the merged set optimised against the views), ``metrics`` (PSNR / SSIM), ``baseline``
(per-scene 3DGS optimisation with the same rasterizer)."""
