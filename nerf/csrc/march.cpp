// Fused ray marching through an occupancy grid for the CPU (OpenMP): the uncontracted case.
// The plain-PyTorch reference is nerf.fast._march_range_reference; tests compare the two bit for bit.
//
// For ray i and candidate step k0 <= k < k1 (every operation rounded to float32, in PyTorch's order):
//   t = near_i + (k + u_i) * step                              (step: the Python float rounded to float32)
//   x = o_i + t * d_i                                           (per axis)
//   c = clamp(int64((x + 1) * 0.5 * res), 0, res - 1)           (per axis; OccupancyGrid.cell_index)
// the sample is kept when t < far_i and occupied[c_x + res * (c_y + res * c_z)].
// Outputs are ray-major, k ascending: the order of nonzero() over [n, K].
//
// Two passes over the rays: count each ray's samples, exclusive prefix sum, fill. No [n, K] temporaries. Each
// ray's steps go in blocks of kBlock, computed branch-free (vectorised), then tested against the grid; the
// first block that ends past far ends the ray. Cell indices are int32: res <= 1290 (1290^3 < 2^31), and
// steps lie in [-2^24, 2^24], where k is exact as a float (nerf.kernels.MARCH_MAX_RES, MARCH_MAX_STEPS).
// Built with -ffp-contract=off: a fused multiply-add would round t and x differently from PyTorch.
#include <torch/extension.h>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <tuple>
#include <vector>

namespace {

constexpr int kBlock = 16;  // steps computed together (one AVX-512 register of floats)

// One axis of OccupancyGrid.cell_index, ((x + 1) * 0.5 * res).long().clamp(0, res - 1), branch-free so that
// a block of steps vectorises. PyTorch's float -> int64 cast gives INT64_MIN for NaN, +-inf and values past
// the int64 range (x86's "integer indefinite"), which the clamp then makes 0; values in (-1, 0) truncate to 0.
inline int32_t cell_coord(float x, float res_f, float last_f) {
  const float p = (x + 1.0f) * 0.5f * res_f;
  const float clamped = std::min(std::max(p, 0.0f), last_f);  // truncating this equals clamping the truncation
  return (int32_t)((p > -1.0f && p < 9.2233720368547758e18f) ? clamped : 0.0f);  // 2^63: the first float past int64
}

struct Marcher {
  const float *o, *d, *near, *far, *u;
  const bool* occupied;
  int32_t res;
  float res_f, last_f, step;
  int32_t k0, k1;
  bool monotone;  // t is non-decreasing in k (step > 0, finite): a block ending at t >= far ends the ray

  // Calls emit(k, t) for each kept step of ray i, in k order.
  template <typename Emit>
  inline void ray(int64_t i, Emit&& emit) const {
    const float ox = o[3 * i], oy = o[3 * i + 1], oz = o[3 * i + 2];
    const float dx = d[3 * i], dy = d[3 * i + 1], dz = d[3 * i + 2];
    const float ni = near[i], fi = far[i], ui = u[i];
    float t[kBlock];
    int32_t cell[kBlock];
    bool in[kBlock];
    for (int32_t kb = k0; kb < k1; kb += kBlock) {
      for (int j = 0; j < kBlock; ++j) {  // straight-line arithmetic: vectorised
        const float tj = ni + ((float)(kb + j) + ui) * step;
        t[j] = tj;
        in[j] = tj < fi;
        cell[j] = cell_coord(ox + tj * dx, res_f, last_f) +
                  res * (cell_coord(oy + tj * dy, res_f, last_f) + res * cell_coord(oz + tj * dz, res_f, last_f));
      }
      const int nb = std::min(kBlock, k1 - kb);
      for (int j = 0; j < nb; ++j)
        if (in[j] && occupied[cell[j]]) emit(kb + j, t[j]);
      if (monotone && !in[kBlock - 1]) break;
    }
  }
};

void check_rows(const torch::Tensor& a, int64_t n, int64_t cols, const char* name) {
  TORCH_CHECK(a.scalar_type() == torch::kFloat32, name, " must be float32, got ", a.scalar_type());
  TORCH_CHECK(a.dim() == 2 && a.size(0) == n && a.size(1) == cols, name, " must be [", n, ", ", cols, "], got ",
              a.sizes());
}

}  // namespace

std::tuple<torch::Tensor, torch::Tensor, torch::Tensor> march_range(torch::Tensor o, torch::Tensor d,
                                                                     torch::Tensor near, torch::Tensor far,
                                                                     torch::Tensor u, torch::Tensor occupied,
                                                                     int64_t res, double step, int64_t k0, int64_t k1) {
  const int64_t n = o.size(0);
  check_rows(o, n, 3, "o");
  check_rows(d, n, 3, "d");
  check_rows(near, n, 1, "near");
  check_rows(far, n, 1, "far");
  check_rows(u, n, 1, "u");
  TORCH_CHECK(res > 0 && res <= 1290, "res must be in [1, 1290] (cell indices are int32), got ", res);
  TORCH_CHECK(k1 <= k0 || (k0 >= -(1LL << 24) && k1 <= (1LL << 24)),
              "steps must lie in [-2^24, 2^24] (exact as float32), got ", k0, "..", k1);
  TORCH_CHECK(occupied.scalar_type() == torch::kBool && occupied.numel() == res * res * res,
              "occupied must be bool with res^3 = ", res * res * res, " cells, got ", occupied.scalar_type(), " ",
              occupied.sizes());
  o = o.contiguous();
  d = d.contiguous();
  near = near.contiguous();
  far = far.contiguous();
  u = u.contiguous();
  occupied = occupied.contiguous();

  Marcher m;
  m.o = o.data_ptr<float>();
  m.d = d.data_ptr<float>();
  m.near = near.data_ptr<float>();
  m.far = far.data_ptr<float>();
  m.u = u.data_ptr<float>();
  m.occupied = occupied.data_ptr<bool>();
  m.res = (int32_t)res;
  m.res_f = (float)res;
  m.last_f = (float)(res - 1);
  m.step = (float)step;
  m.k0 = (int32_t)k0;
  m.k1 = (int32_t)std::max(k0, k1);
  m.monotone = m.step > 0.0f && std::isfinite(m.step);

  std::vector<int64_t> offset(n + 1, 0);
  // Rays differ widely in length (misses cost nothing): dynamic chunks balance the threads.
#pragma omp parallel for schedule(dynamic, 64)
  for (int64_t i = 0; i < n; ++i) {
    int64_t c = 0;
    m.ray(i, [&](int64_t, float) { ++c; });
    offset[i + 1] = c;
  }
  for (int64_t i = 0; i < n; ++i) offset[i + 1] += offset[i];

  const int64_t total = offset[n];
  auto ray_out = torch::empty({total}, o.options().dtype(torch::kInt64));
  auto k_out = torch::empty({total}, o.options().dtype(torch::kInt64));
  auto t_out = torch::empty({total}, o.options());
  int64_t* rp = ray_out.data_ptr<int64_t>();
  int64_t* kp = k_out.data_ptr<int64_t>();
  float* tp = t_out.data_ptr<float>();
#pragma omp parallel for schedule(dynamic, 64)
  for (int64_t i = 0; i < n; ++i) {
    int64_t j = offset[i];
    m.ray(i, [&](int64_t k, float t) {
      rp[j] = i;
      kp[j] = k;
      tp[j] = t;
      ++j;
    });
  }
  return {ray_out, k_out, t_out};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("march_range", &march_range, "uniform steps of rays in occupied cells (uncontracted)");
}
