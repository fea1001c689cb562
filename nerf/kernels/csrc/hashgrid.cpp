// Fused multi-resolution hash-grid encoding for the CPU (OpenMP), forward and table gradient.
// The plain-PyTorch reference is nerf.encodings.hash_encode_reference; tests compare the two.
//
// x:     [n, 3] float32 positions in [-1, 1]^3 (clamped)
// table: [L, T, F] float32
// out:   [n, L * F] float32, level-major
#include <torch/extension.h>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

inline int64_t corner_index(int64_t cx, int64_t cy, int64_t cz, int64_t res, int64_t table_size, bool dense) {
  if (dense) {
    const int64_t r1 = res + 1;
    return cx + r1 * (cy + r1 * cz);
  }
  const uint64_t h = (uint64_t)cx * 1ull ^ (uint64_t)cy * 2654435761ull ^ (uint64_t)cz * 805459861ull;
  // Table sizes are powers of two (checked by the caller): the modulo is a mask.
  return (int64_t)(h & (uint64_t)(table_size - 1));
}

struct Cell {
  int64_t idx[8];
  float w[8];
};

inline void cell_at(const float* p3, int64_t res, int64_t table_size, bool dense, Cell& c) {
  float frac[3];
  int64_t base[3];
  for (int k = 0; k < 3; ++k) {
    float u = (std::min(std::max(p3[k], -1.0f), 1.0f) + 1.0f) * 0.5f;
    float p = u * (float)res;
    float f = std::floor(p);
    f = std::min(std::max(f, 0.0f), (float)(res - 1));
    base[k] = (int64_t)f;
    frac[k] = p - f;
  }
  for (int corner = 0; corner < 8; ++corner) {
    int64_t cx = base[0] + (corner & 1), cy = base[1] + ((corner >> 1) & 1), cz = base[2] + ((corner >> 2) & 1);
    float w = 1.0f;
    w *= (corner & 1) ? frac[0] : 1.0f - frac[0];
    w *= ((corner >> 1) & 1) ? frac[1] : 1.0f - frac[1];
    w *= ((corner >> 2) & 1) ? frac[2] : 1.0f - frac[2];
    c.idx[corner] = corner_index(cx, cy, cz, res, table_size, dense);
    c.w[corner] = w;
  }
}

}  // namespace

torch::Tensor hash_encode_forward(torch::Tensor x, torch::Tensor table, std::vector<int64_t> resolutions) {
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3, "x must be [n, 3], got ", x.sizes());
  TORCH_CHECK(table.dim() == 3, "table must be [L, T, F], got ", table.sizes());
  TORCH_CHECK(x.scalar_type() == torch::kFloat32 && table.scalar_type() == torch::kFloat32, "float32 inputs expected");
  x = x.contiguous();
  table = table.contiguous();
  const int64_t n = x.size(0), L = table.size(0), T = table.size(1), F = table.size(2);
  TORCH_CHECK((int64_t)resolutions.size() == L, "one resolution per level expected");
  TORCH_CHECK(T > 0 && (T & (T - 1)) == 0, "table size must be a power of two, got ", T);
  auto out = torch::empty({n, L * F}, x.options());
  const float* xp = x.data_ptr<float>();
  const float* tp = table.data_ptr<float>();
  float* op = out.data_ptr<float>();
  // Level-outer loops: each level's table (T * F floats) stays in cache while all points visit it.
  for (int64_t l = 0; l < L; ++l) {
    const int64_t res = resolutions[l];
    const bool dense = (res + 1) * (res + 1) * (res + 1) <= T;
    const float* tl = tp + l * T * F;
#pragma omp parallel for schedule(static)
    for (int64_t i = 0; i < n; ++i) {
      Cell c;
      cell_at(xp + 3 * i, res, T, dense, c);
      float* o = op + i * L * F + l * F;
      for (int64_t f = 0; f < F; ++f) o[f] = 0.0f;
      for (int corner = 0; corner < 8; ++corner) {
        const float* e = tl + c.idx[corner] * F;
        for (int64_t f = 0; f < F; ++f) o[f] += c.w[corner] * e[f];
      }
    }
  }
  return out;
}

torch::Tensor hash_encode_backward(torch::Tensor grad_out, torch::Tensor x, int64_t table_size, int64_t features,
                                   std::vector<int64_t> resolutions) {
  grad_out = grad_out.contiguous().to(torch::kFloat32);
  x = x.contiguous();
  const int64_t n = x.size(0), L = (int64_t)resolutions.size(), T = table_size, F = features;
  auto grad_table = torch::zeros({L, T, F}, x.options());
  const float* xp = x.data_ptr<float>();
  const float* gp = grad_out.data_ptr<float>();
  float* gt = grad_table.data_ptr<float>();
  // Levels write disjoint parts of the table: one thread per level needs no atomics.
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t l = 0; l < L; ++l) {
    const int64_t res = resolutions[l];
    const bool dense = (res + 1) * (res + 1) * (res + 1) <= T;
    float* tl = gt + l * T * F;
    Cell c;
    for (int64_t i = 0; i < n; ++i) {
      cell_at(xp + 3 * i, res, T, dense, c);
      const float* g = gp + i * L * F + l * F;
      for (int corner = 0; corner < 8; ++corner) {
        float* e = tl + c.idx[corner] * F;
        for (int64_t f = 0; f < F; ++f) e[f] += c.w[corner] * g[f];
      }
    }
  }
  return grad_table;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("hash_encode_forward", &hash_encode_forward, "hash-grid encoding (forward)");
  m.def("hash_encode_backward", &hash_encode_backward, "hash-grid encoding (table gradient)");
}
