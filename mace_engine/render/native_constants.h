// The thresholds the compiled renderer shares with composite.py and rasterize.py: alpha < 1/255 or a
// Mahalanobis^2 beyond 9 (the 3-sigma cut-off) draws nothing, alpha is capped at 0.99, and a pixel stops before
// the splat that would take its transmittance below 1e-4. Doubles, cast to the dtype compared in, as torch casts
// the Python constants.
#pragma once

constexpr double kAlphaMin = 1.0 / 255.0;
constexpr double kAlphaMax = 0.99;
constexpr double kTMin = 1e-4;
constexpr double kCutoff2 = 9.0;
