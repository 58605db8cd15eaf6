"""Feed-forward Gaussian splats from a frozen localizer: ``head`` (the convolutional Gaussian head),
``views`` (what the localizer gives each view: features, points, pose), ``train`` (fitting the head by
rendering), ``merge`` (one scene from per-view Gaussians), ``metrics`` (PSNR / SSIM), ``baseline``
(per-scene 3DGS optimisation with the same rasterizer)."""
