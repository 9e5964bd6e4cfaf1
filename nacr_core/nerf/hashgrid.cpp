// The multiresolution hash-grid encoding on CPU, fused: each point's corner indices and
// trilinear weights live in registers, and its features are gathered straight from the
// table's rows, instead of PyTorch materialising (8, levels x points) index and weight
// tensors and gathering one feature column at a time. Arithmetic and summation order follow
// encoding.py's PyTorch path, so both give the same values (tests/test_nerf.py).
//
// levels: (L, 3) int64 rows (resolution, row offset, dense); primes: (3,) int32, already
// reduced by the table mask (HashEncoding's own buffer). Dense levels index (x, y, z)
// row-major; hashed levels XOR the per-axis hashes (a (p & m)) & m, which equals the usual
// (a p) & m without overflow.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

struct Level {
  int64_t res, off;
  bool dense;
};

std::vector<Level> read_levels(const at::Tensor& levels) {
  TORCH_CHECK(levels.dim() == 2 && levels.size(1) == 3 && levels.scalar_type() == at::kLong,
              "levels must be an (L, 3) int64 tensor");
  auto l = levels.contiguous();
  const int64_t* p = l.data_ptr<int64_t>();
  std::vector<Level> out(l.size(0));
  for (int64_t i = 0; i < l.size(0); ++i) out[i] = {p[3 * i], p[3 * i + 1], p[3 * i + 2] != 0};
  return out;
}

// Corner k = 4 cx + 2 cy + cz: its table row idx[k] and weight w[k]; wt[a][c] the axis-a
// weight of side c (1 - frac, frac), kept for the points' gradient.
template <typename T>
inline void corners(const T* x, const Level& lv, const int64_t* primes, int64_t mask,
                    int64_t idx[8], T w[8], T wt[3][2]) {
  const T r = static_cast<T>(lv.res);
  int64_t b[3];
  for (int a = 0; a < 3; ++a) {
    const T s = x[a] * r;
    T base = std::floor(s);
    if (!(base >= 0)) base = 0;  // also NaN: its weights stay NaN, its rows in range
    if (base > r - 1) base = r - 1;
    const T f = s - base;
    wt[a][0] = 1 - f;
    wt[a][1] = f;
    b[a] = static_cast<int64_t>(base);
  }
  int64_t ax[3][2];
  if (lv.dense) {
    const int64_t r1 = lv.res + 1;
    const int64_t step[3] = {r1 * r1, r1, 1};
    for (int a = 0; a < 3; ++a) {
      ax[a][0] = b[a] * step[a];
      ax[a][1] = ax[a][0] + step[a];
    }
  } else {
    for (int a = 0; a < 3; ++a) {
      ax[a][0] = (b[a] * primes[a]) & mask;
      ax[a][1] = (ax[a][0] + primes[a]) & mask;
    }
  }
  for (int k = 0; k < 8; ++k) {
    const int cx = k >> 2, cy = (k >> 1) & 1, cz = k & 1;
    idx[k] = (lv.dense ? ax[0][cx] + ax[1][cy] + ax[2][cz] : ax[0][cx] ^ ax[1][cy] ^ ax[2][cz]) +
             lv.off;
    w[k] = wt[0][cx] * wt[1][cy] * wt[2][cz];
  }
}

// One call's inputs, checked and made contiguous.
struct Inputs {
  at::Tensor x, table;
  int64_t prime[3];
  std::vector<Level> lv;
  int64_t N, L, F;

  Inputs(const at::Tensor& x_in, const at::Tensor& table_in, const at::Tensor& levels,
         const at::Tensor& primes_in)
      : x(x_in.contiguous()), table(table_in.contiguous()), lv(read_levels(levels)) {
    TORCH_CHECK(x.device().is_cpu() && table.device().is_cpu(), "hash grid kernel: CPU tensors");
    TORCH_CHECK(x.dim() == 2 && x.size(1) == 3, "points must be (N, 3)");
    TORCH_CHECK(table.dim() == 2 && table.scalar_type() == x.scalar_type(),
                "table must be (rows, F) of the points' dtype");
    TORCH_CHECK(primes_in.numel() == 3 && primes_in.scalar_type() == at::kInt,
                "primes: 3 int32");
    const auto primes = primes_in.contiguous();
    const int32_t* p = primes.data_ptr<int32_t>();
    for (int a = 0; a < 3; ++a) prime[a] = p[a];
    N = x.size(0);
    L = lv.size();
    F = table.size(1);
  }

  at::Tensor gradient(const at::Tensor& grad) const {
    TORCH_CHECK(grad.dim() == 2 && grad.size(0) == N && grad.size(1) == L * F &&
                    grad.scalar_type() == x.scalar_type(),
                "gradient must be (N, L * F) of the points' dtype");
    return grad.contiguous();
  }
};

at::Tensor hash_forward(const at::Tensor& x_in, const at::Tensor& table_in,
                        const at::Tensor& levels, const at::Tensor& primes_in, int64_t mask) {
  const Inputs in(x_in, table_in, levels, primes_in);
  const auto& lv = in.lv;
  const int64_t N = in.N, L = in.L, F = in.F;
  auto out = at::empty({N, L * F}, in.x.options());
  const int64_t* primes = in.prime;
  AT_DISPATCH_FLOATING_TYPES(in.x.scalar_type(), "hash_forward", [&] {
    const scalar_t* xp = in.x.data_ptr<scalar_t>();
    const scalar_t* tp = in.table.data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    at::parallel_for(0, N, 256, [&](int64_t lo, int64_t hi) {
      int64_t idx[8];
      scalar_t w[8], wt[3][2];
      for (int64_t n = lo; n < hi; ++n) {
        for (int64_t l = 0; l < L; ++l) {
          corners(xp + 3 * n, lv[l], primes, mask, idx, w, wt);
          scalar_t* o = op + n * L * F + l * F;
          for (int64_t f = 0; f < F; ++f) {
            scalar_t acc = w[0] * tp[idx[0] * F + f];
            for (int k = 1; k < 8; ++k) acc += w[k] * tp[idx[k] * F + f];
            o[f] = acc;
          }
        }
      }
    });
  });
  return out;
}

// The gradients of the table and of the points, each only where asked for (an undefined
// tensor otherwise). The table's runs one level per task: a level owns its rows, so no two
// tasks write the same row, and within a row the sum runs corner by corner, then point by
// point, the order of the PyTorch path's bincount. The points' runs through the trilinear
// weights (the rows are piecewise constant in x).
std::tuple<at::Tensor, at::Tensor> hash_backward(const at::Tensor& grad_in, const at::Tensor& x_in,
                                                 const at::Tensor& table_in,
                                                 const at::Tensor& levels,
                                                 const at::Tensor& primes_in, int64_t mask,
                                                 bool table_grad, bool points_grad) {
  const Inputs in(x_in, table_in, levels, primes_in);
  const auto& lv = in.lv;
  const int64_t N = in.N, L = in.L, F = in.F;
  const auto grad = in.gradient(grad_in);
  at::Tensor g_table, g_x;
  const int64_t* primes = in.prime;
  AT_DISPATCH_FLOATING_TYPES(in.x.scalar_type(), "hash_backward", [&] {
    const scalar_t* xp = in.x.data_ptr<scalar_t>();
    const scalar_t* gp = grad.data_ptr<scalar_t>();
    const scalar_t* tp = in.table.data_ptr<scalar_t>();
    if (table_grad) {
      g_table = at::zeros_like(in.table);
      scalar_t* out = g_table.data_ptr<scalar_t>();
      at::parallel_for(0, L, 1, [&](int64_t lo, int64_t hi) {
        std::vector<int64_t> idx(8 * N);
        std::vector<scalar_t> w(8 * N), g(N * F);
        int64_t ci[8];
        scalar_t cw[8], wt[3][2];
        for (int64_t l = lo; l < hi; ++l) {
          for (int64_t n = 0; n < N; ++n) {
            corners(xp + 3 * n, lv[l], primes, mask, ci, cw, wt);
            for (int k = 0; k < 8; ++k) {
              idx[k * N + n] = ci[k];
              w[k * N + n] = cw[k];
            }
            for (int64_t f = 0; f < F; ++f) g[n * F + f] = gp[n * L * F + l * F + f];
          }
          for (int k = 0; k < 8; ++k)
            for (int64_t n = 0; n < N; ++n) {
              scalar_t* row = out + idx[k * N + n] * F;
              const scalar_t wk = w[k * N + n];
              for (int64_t f = 0; f < F; ++f) row[f] += wk * g[n * F + f];
            }
        }
      });
    }
    if (points_grad) {
      g_x = at::empty_like(in.x);
      scalar_t* op = g_x.data_ptr<scalar_t>();
      at::parallel_for(0, N, 256, [&](int64_t lo, int64_t hi) {
        int64_t idx[8];
        scalar_t w[8], wt[3][2];
        for (int64_t n = lo; n < hi; ++n) {
          scalar_t g[3] = {0, 0, 0};
          for (int64_t l = 0; l < L; ++l) {
            corners(xp + 3 * n, lv[l], primes, mask, idx, w, wt);
            const scalar_t* go = gp + n * L * F + l * F;
            scalar_t gfrac[3] = {0, 0, 0};
            for (int k = 0; k < 8; ++k) {
              scalar_t gw = 0;  // d loss / d w[k]
              for (int64_t f = 0; f < F; ++f) gw += tp[idx[k] * F + f] * go[f];
              const int c[3] = {k >> 2, (k >> 1) & 1, k & 1};
              for (int a = 0; a < 3; ++a) {  // d w[k] / d frac_a: the other two axes' weights
                const int a1 = (a + 1) % 3, a2 = (a + 2) % 3;
                gfrac[a] += (c[a] ? gw : -gw) * (wt[a1][c[a1]] * wt[a2][c[a2]]);
              }
            }
            for (int a = 0; a < 3; ++a) g[a] += gfrac[a] * static_cast<scalar_t>(lv[l].res);
          }
          for (int a = 0; a < 3; ++a) op[3 * n + a] = g[a];
        }
      });
    }
  });
  return {g_table, g_x};
}

}  // namespace

TORCH_LIBRARY(nacr_hashgrid, m) {
  m.def("forward", &hash_forward);
  m.def("backward", &hash_backward);
}
