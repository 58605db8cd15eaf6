// The compiled renderer's Python module: native_bin.cpp (depth order, binning),
// native_composite.cpp (compositing) and native_project.cpp (EWA projection), loaded by native.py.
#include <torch/extension.h>

#include <vector>

torch::Tensor depth_order(torch::Tensor depths, torch::Tensor valid);
std::vector<torch::Tensor> bin_tiles(torch::Tensor means, torch::Tensor conics, torch::Tensor opac,
                                     torch::Tensor order, int64_t width, int64_t height, int64_t tile);
std::vector<torch::Tensor> composite_forward(torch::Tensor means, torch::Tensor conics, torch::Tensor opac,
                                             torch::Tensor colors, torch::Tensor offsets, torch::Tensor ids,
                                             int64_t width, int64_t height, int64_t tile);
torch::Tensor composite_backward(torch::Tensor means, torch::Tensor conics, torch::Tensor opac,
                                 torch::Tensor colors, torch::Tensor offsets, torch::Tensor ids, int64_t width,
                                 int64_t height, int64_t tile, torch::Tensor T_final, torch::Tensor last,
                                 torch::Tensor g_image, torch::Tensor g_T);
std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                           torch::Tensor w2c, torch::Tensor K, int64_t width, int64_t height,
                                           double near, double low_pass, double cutoff);
torch::Tensor could_be_visible(torch::Tensor means, torch::Tensor scales, torch::Tensor w2c, torch::Tensor K,
                               int64_t width, int64_t height, double near, double low_pass, double cutoff);
std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                            torch::Tensor w2c, torch::Tensor K, int64_t width, int64_t height,
                                            double near, double low_pass, double cutoff, torch::Tensor g_means2d,
                                            torch::Tensor g_depths, torch::Tensor g_conics);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("depth_order", &depth_order, "valid splats' ids, nearest first (a stable radix sort)");
  m.def("bin_tiles", &bin_tiles, "(tile, splat) entries, sorted by tile then depth");
  m.def("composite_forward", &composite_forward, "tile compositing, forward");
  m.def("composite_backward", &composite_backward, "tile compositing, per-entry gradients");
  m.def("project_forward", &project_forward, "EWA projection, forward");
  m.def("could_be_visible", &could_be_visible, "the view cull's mask");
  m.def("project_backward", &project_backward, "EWA projection, backward");
}
