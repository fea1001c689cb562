// Fused ray marching through an occupancy grid for the CPU (OpenMP): uncontracted and contracted rays.
// The plain-PyTorch reference is nerf.fast._march_range_reference; tests compare the two bit for bit.
//
// Every operation is rounded to float32, in PyTorch's order; step is the Python float rounded to float32.
// Uncontracted (march_range), for ray i and candidate step k0 <= k < k1:
//   t = near_i + (k + u_i) * step
//   x = o_i + t * d_i                                           (per axis)
//   c = clamp(int64((x + 1) * 0.5 * res), 0, res - 1)           (per axis; OccupancyGrid.cell_index)
// the sample is kept when t < far_i and occupied[c_x + res * (c_y + res * c_z)].
// Contracted (march_range_contracted; nerf.contraction's Spacing p0, p1, r, q, t_lo, t_hi, u_lo, u_hi per ray):
//   s = u_lo + (k + u_i) * step                                 (the stepping coordinate)
//   t = Spacing.t_of(s), x = o_i + t * d_i, c = the cell of grid_coords(x) = contract(x) / 2
// the sample is kept when s < u_hi and the cell is occupied; it returns s as well.
// Outputs are ray-major, k ascending: the order of nonzero() over [n, K].
//
// One pass over the rays into per-chunk buffers, an exclusive prefix sum of the counts, a copy: no [n, K]
// temporaries, and each step computed once. Each ray's steps go in blocks of kBlock, computed branch-free
// (vectorised), then tested against the grid; the first block that ends past far (u_hi) ends the ray. Cell
// indices are int32: res <= 1290 (1290^3 < 2^31), and steps lie in [-2^24, 2^24], where k is exact as a float
// (nerf.kernels.MARCH_MAX_RES, MARCH_MAX_STEPS).
// Built with -ffp-contract=off: a fused multiply-add would round t and x differently from PyTorch.
#include <torch/extension.h>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <tuple>
#include <vector>

namespace {

constexpr int kBlock = 16;  // steps computed together (one AVX-512 register of floats)
constexpr float kMinDen = 1e-12f;  // nerf.contraction.MIN_DEN as PyTorch's clamp_min rounds it (float32)

// One axis of OccupancyGrid.cell_index, ((x + 1) * 0.5 * res).long().clamp(0, res - 1), branch-free so that
// a block of steps vectorises. PyTorch's float -> int64 cast gives INT64_MIN for NaN, +-inf and values past
// the int64 range (x86's "integer indefinite"), which the clamp then makes 0; values in (-1, 0) truncate to 0.
inline int32_t cell_coord(float x, float res_f, float last_f) {
  const float p = (x + 1.0f) * 0.5f * res_f;
  const float clamped = std::min(std::max(p, 0.0f), last_f);  // truncating this equals clamping the truncation
  return (int32_t)((p > -1.0f && p < 9.2233720368547758e18f) ? clamped : 0.0f);  // 2^63: the first float past int64
}

// torch.maximum / torch.minimum / clamp_min / amax: a NaN in either argument gives NaN (std::max and std::min
// drop a NaN in one of the two places). Equal arguments give b, as PyTorch's vectorised maximum does.
inline float max_nan(float a, float b) { return (a > b || a != a) ? a : b; }
inline float min_nan(float a, float b) { return (a < b || a != a) ? a : b; }

struct Marcher {
  const float *o, *d, *near, *far, *u;
  const bool* occupied;
  int32_t res;
  float res_f, last_f, step;
  int32_t k0, k1;
  bool monotone;  // t is non-decreasing in k (step > 0, finite): a block ending at t >= far ends the ray

  // Calls emit(k, t, t) for each kept step of ray i, in k order (the stepping coordinate is t itself).
  template <typename Emit>
  inline void ray(int64_t i, Emit&& emit) const {
    const float ox = o[3 * i], oy = o[3 * i + 1], oz = o[3 * i + 2];
    const float dx = d[3 * i], dy = d[3 * i + 1], dz = d[3 * i + 2];
    const float ni = near[i], fi = far[i], ui = u[i];
    float t[kBlock];
    int32_t cell[kBlock];
    int32_t in[kBlock];  // int32, not bool: the block's loop then vectorises at the floats' width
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
        if (in[j] && occupied[cell[j]]) emit(kb + j, t[j], t[j]);
      if (monotone && !in[kBlock - 1]) break;
    }
  }
};

// One axis of grid_coords(x) = 0.5 * contract(x), as nerf.contraction computes it: with r = ||x||_inf and
// outside = r > 1, where(outside, (2 - 1 / r) * (x / r), x) (scale = 2 - 1 / r), then 0.5 * that.
inline float grid_coord(float x, bool outside, float r, float scale) {
  return 0.5f * (outside ? scale * (x / r) : x);
}

struct ContractedMarcher {
  const float *o, *d, *u;
  const float *p0, *p1, *r, *q, *t_lo, *t_hi, *u_lo, *u_hi;  // Spacing's fields, one float per ray
  const bool* occupied;
  int32_t res;
  float res_f, last_f, step;
  int32_t k0, k1;
  bool monotone;  // s is non-decreasing in k (step > 0, finite): a block ending at s >= u_hi ends the ray

  // Calls emit(k, t, s) for each kept step of ray i, in k order.
  template <typename Emit>
  inline void ray(int64_t i, Emit&& emit) const {
    const float ox = o[3 * i], oy = o[3 * i + 1], oz = o[3 * i + 2];
    const float dx = d[3 * i], dy = d[3 * i + 1], dz = d[3 * i + 2];
    const float ui = u[i], p0i = p0[i], p1i = p1[i], ri = r[i], qi = q[i];
    const float t_loi = t_lo[i], t_hii = t_hi[i], u_loi = u_lo[i], u_hii = u_hi[i];
    const float inv_r = 1.0f / ri;  // 1.0 / r: r.reciprocal() * 1.0, the product exact
    const float length = p1i - p0i;
    float t[kBlock], s[kBlock];
    int32_t cell[kBlock];
    int32_t in[kBlock];  // int32, not bool: the block's loop then vectorises at the floats' width
    for (int32_t kb = k0; kb < k1; kb += kBlock) {
      for (int j = 0; j < kBlock; ++j) {  // straight-line arithmetic: vectorised
        const float sj = u_loi + ((float)(kb + j) + ui) * step;
        s[j] = sj;
        in[j] = sj < u_hii;
        // Spacing.t_of: where(s < 0, front, where(s > length, beyond, p0 + s)), each branch's operations as
        // written there; only the chosen branch's denominator is computed (one division instead of two).
        const bool front = sj < 0.0f, beyond = sj > length;
        const float a = (front ? sj : sj - length) / qi;       // s / q  or  (s - length) / q
        const float den = front ? inv_r + a : inv_r - a;       // safe_inv's argument
        const float inv = 1.0f / max_nan(den, kMinDen);        // safe_inv: 1.0 / x.clamp_min(MIN_DEN)
        const float linear = p0i + sj;
        const float tf = p0i - (inv - ri), tb = p1i + (inv - ri);
        const float tj = min_nan(max_nan(front ? tf : (beyond ? tb : linear), t_loi), t_hii);
        t[j] = tj;
        // grid_coords(o + t d)
        const float x = ox + tj * dx, y = oy + tj * dy, z = oz + tj * dz;
        const float rj = max_nan(max_nan(std::fabs(x), std::fabs(y)), std::fabs(z));  // inf_norm: amax
        const bool outside = rj > 1.0f;
        const float safe_r = outside ? rj : 1.0f;
        const float scale = 2.0f - 1.0f / safe_r;
        cell[j] = cell_coord(grid_coord(x, outside, safe_r, scale), res_f, last_f) +
                  res * (cell_coord(grid_coord(y, outside, safe_r, scale), res_f, last_f) +
                         res * cell_coord(grid_coord(z, outside, safe_r, scale), res_f, last_f));
      }
      const int nb = std::min(kBlock, k1 - kb);
      for (int j = 0; j < nb; ++j)
        if (in[j] && occupied[cell[j]]) emit(kb + j, t[j], s[j]);
      if (monotone && !in[kBlock - 1]) break;
    }
  }
};

// Marches every ray once, in chunks of kChunk rays (dynamic: rays differ widely in length, misses cost nothing),
// each chunk's samples kept in its own buffer; then prefix-sums the rays' counts and copies the buffers into
// (ray, k, t) and, with_s, the stepping coordinate s.
template <typename M>
std::vector<torch::Tensor> march_rays(const M& m, int64_t n, const torch::TensorOptions& options, bool with_s) {
  constexpr int64_t kChunk = 64;
  struct Sample {
    int32_t k;
    float t, s;
  };
  const int64_t n_chunks = (n + kChunk - 1) / kChunk;
  std::vector<std::vector<Sample>> found(n_chunks);
  std::vector<int64_t> offset(n + 1, 0);
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t c = 0; c < n_chunks; ++c) {
    std::vector<Sample>& f = found[c];
    for (int64_t i = c * kChunk; i < std::min(n, (c + 1) * kChunk); ++i) {
      const size_t before = f.size();
      m.ray(i, [&](int32_t k, float t, float s) { f.push_back({k, t, s}); });
      offset[i + 1] = (int64_t)(f.size() - before);
    }
  }
  for (int64_t i = 0; i < n; ++i) offset[i + 1] += offset[i];

  const int64_t total = offset[n];
  auto ray_out = torch::empty({total}, options.dtype(torch::kInt64));
  auto k_out = torch::empty({total}, options.dtype(torch::kInt64));
  auto t_out = torch::empty({total}, options);
  auto s_out = torch::empty({with_s ? total : 0}, options);
  int64_t* rp = ray_out.data_ptr<int64_t>();
  int64_t* kp = k_out.data_ptr<int64_t>();
  float* tp = t_out.data_ptr<float>();
  float* sp = s_out.data_ptr<float>();
#pragma omp parallel for schedule(static)
  for (int64_t c = 0; c < n_chunks; ++c) {
    const Sample* f = found[c].data();
    for (int64_t i = c * kChunk; i < std::min(n, (c + 1) * kChunk); ++i) {
      for (int64_t j = offset[i]; j < offset[i + 1]; ++j, ++f) {
        rp[j] = i;
        kp[j] = f->k;
        tp[j] = f->t;
        if (with_s) sp[j] = f->s;
      }
    }
  }
  if (with_s) return {ray_out, k_out, t_out, s_out};
  return {ray_out, k_out, t_out};
}

void check_rows(const torch::Tensor& a, int64_t n, int64_t cols, const char* name) {
  TORCH_CHECK(a.scalar_type() == torch::kFloat32, name, " must be float32, got ", a.scalar_type());
  TORCH_CHECK(a.dim() == 2 && a.size(0) == n && a.size(1) == cols, name, " must be [", n, ", ", cols, "], got ",
              a.sizes());
}

// The checks both entries share; sets the grid and step fields of m.
template <typename M>
void set_grid_and_steps(M& m, torch::Tensor& occupied, int64_t res, double step, int64_t k0, int64_t k1) {
  TORCH_CHECK(res > 0 && res <= 1290, "res must be in [1, 1290] (cell indices are int32), got ", res);
  TORCH_CHECK(k1 <= k0 || (k0 >= -(1LL << 24) && k1 <= (1LL << 24)),
              "steps must lie in [-2^24, 2^24] (exact as float32), got ", k0, "..", k1);
  TORCH_CHECK(occupied.scalar_type() == torch::kBool && occupied.numel() == res * res * res,
              "occupied must be bool with res^3 = ", res * res * res, " cells, got ", occupied.scalar_type(), " ",
              occupied.sizes());
  occupied = occupied.contiguous();
  m.occupied = occupied.data_ptr<bool>();
  m.res = (int32_t)res;
  m.res_f = (float)res;
  m.last_f = (float)(res - 1);
  m.step = (float)step;
  m.k0 = (int32_t)k0;
  m.k1 = (int32_t)std::max(k0, k1);
  m.monotone = m.step > 0.0f && std::isfinite(m.step);
}

// Checks a per-ray input ([n, cols] float32), makes it contiguous in place and returns its data.
const float* rows(torch::Tensor& a, int64_t n, int64_t cols, const char* name) {
  check_rows(a, n, cols, name);
  a = a.contiguous();
  return a.data_ptr<float>();
}

}  // namespace

std::tuple<torch::Tensor, torch::Tensor, torch::Tensor> march_range(torch::Tensor o, torch::Tensor d,
                                                                     torch::Tensor near, torch::Tensor far,
                                                                     torch::Tensor u, torch::Tensor occupied,
                                                                     int64_t res, double step, int64_t k0, int64_t k1) {
  const int64_t n = o.size(0);
  Marcher m;
  m.o = rows(o, n, 3, "o");
  m.d = rows(d, n, 3, "d");
  m.near = rows(near, n, 1, "near");
  m.far = rows(far, n, 1, "far");
  m.u = rows(u, n, 1, "u");
  set_grid_and_steps(m, occupied, res, step, k0, k1);
  auto out = march_rays(m, n, o.options(), false);
  return {out[0], out[1], out[2]};
}

std::tuple<torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor> march_range_contracted(
    torch::Tensor o, torch::Tensor d, torch::Tensor u, torch::Tensor p0, torch::Tensor p1, torch::Tensor r,
    torch::Tensor q, torch::Tensor t_lo, torch::Tensor t_hi, torch::Tensor u_lo, torch::Tensor u_hi,
    torch::Tensor occupied, int64_t res, double step, int64_t k0, int64_t k1) {
  const int64_t n = o.size(0);
  ContractedMarcher m;
  m.o = rows(o, n, 3, "o");
  m.d = rows(d, n, 3, "d");
  m.u = rows(u, n, 1, "u");
  m.p0 = rows(p0, n, 1, "p0");
  m.p1 = rows(p1, n, 1, "p1");
  m.r = rows(r, n, 1, "r");
  m.q = rows(q, n, 1, "q");
  m.t_lo = rows(t_lo, n, 1, "t_lo");
  m.t_hi = rows(t_hi, n, 1, "t_hi");
  m.u_lo = rows(u_lo, n, 1, "u_lo");
  m.u_hi = rows(u_hi, n, 1, "u_hi");
  set_grid_and_steps(m, occupied, res, step, k0, k1);
  auto out = march_rays(m, n, o.options(), true);
  return {out[0], out[1], out[2], out[3]};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("march_range", &march_range, "uniform steps of rays in occupied cells (uncontracted)");
  m.def("march_range_contracted", &march_range_contracted,
        "uniform steps of the stepping coordinate of contracted rays in occupied cells");
}
