// EWA projection of 3D Gaussians (raster/project.py), forward and exact backward.
//
// The same arithmetic as `project_torch` in raster/project.py, written out per Gaussian so one
// pass replaces the ~150 small tensor operations (and their autograd nodes) of the PyTorch
// version. The camera (viewmat, K) is a constant: no gradient flows to it. A culled Gaussian
// (behind the near plane, or with a degenerate 2D covariance) gets the placeholder values of the
// PyTorch version and a zero gradient: the rasteriser never reads it.
//
// Two kernels with the same results bit for bit: the per-Gaussian one (session 5's, kept verbatim:
// every fit in the README rests on its roundings) and a batched one that runs a vector register of
// Gaussians at a time (about 5x faster). The build compiles with -ffp-contract=fast (GCC's default
// in C++), so the compiler fuses some a * b + c into one rounding, and where it does depends on the
// code's shape; the batched kernel reproduces the per-Gaussian kernel's choices (see compute_batch).
//
// Registered as torch.ops.econsg_project.{forward,backward} (batched) and
// {forward_single,backward_single} (per Gaussian, the reference the tests hold the batched one to).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "simd.h"
#include "threads.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

#if defined(__AVX__)
#include <immintrin.h>
#endif

namespace {

constexpr int TILE = 16;
constexpr double EPS2D = 0.3;  // raster/project.py EPS2D

using econsg::parallel_chunks;
using econsg::Lanes;
using econsg::LANE_BYTES;
using econsg::rounded;

struct Camera {
  double R[3][3], t[3], fx, fy, cx, cy, lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg, near;
  int W, H;
};

Camera make_camera(const at::Tensor& viewmat, const at::Tensor& K, int64_t W, int64_t H, double near) {
  auto vm = viewmat.to(at::kDouble).contiguous();
  auto k = K.to(at::kDouble).contiguous();
  const double* v = vm.data_ptr<double>();
  const double* kk = k.data_ptr<double>();
  Camera c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[i][j] = v[4 * i + j];
    c.t[i] = v[4 * i + 3];
  }
  c.fx = kk[0];
  c.fy = kk[4];
  c.cx = kk[2];
  c.cy = kk[5];
  const double tan_fovx = 0.5 * double(W) / c.fx, tan_fovy = 0.5 * double(H) / c.fy;
  c.lim_x_pos = (double(W) - c.cx) / c.fx + 0.3 * tan_fovx;
  c.lim_x_neg = c.cx / c.fx + 0.3 * tan_fovx;
  c.lim_y_pos = (double(H) - c.cy) / c.fy + 0.3 * tan_fovy;
  c.lim_y_neg = c.cy / c.fy + 0.3 * tan_fovy;
  c.near = near;
  c.W = int(W);
  c.H = int(H);
  return c;
}

// Everything the backward needs of one Gaussian, recomputed from the inputs (cheaper than storing).
template <typename T>
struct Local {
  T x, y, z, inv_z, tx, ty, jx, jx_z, jy, jy_z;
  bool clamp_x, clamp_y, valid;
  T qn[4], qnorm, r[3][3], jw0[3], jw1[3], m0[3], m1[3], u0[3], u1[3], a, b, c, det;
};

template <typename T>
inline void compute_local(const Camera& cam, const T* mean, const T* quat, const T* scale, Local<T>& L) {
  const T m[3] = {mean[0], mean[1], mean[2]};
  T p[3];
  for (int i = 0; i < 3; ++i) p[i] = T(cam.R[i][0]) * m[0] + T(cam.R[i][1]) * m[1] + T(cam.R[i][2]) * m[2] + T(cam.t[i]);
  L.x = p[0];
  L.y = p[1];
  L.z = p[2];
  L.valid = L.z > T(cam.near);
  const T zs = L.valid ? L.z : T(1);
  L.inv_z = T(1) / zs;
  const T xz = L.x / zs, yz = L.y / zs;
  const T cxv = std::min(std::max(xz, T(-cam.lim_x_neg)), T(cam.lim_x_pos));
  const T cyv = std::min(std::max(yz, T(-cam.lim_y_neg)), T(cam.lim_y_pos));
  L.clamp_x = cxv != xz;
  L.clamp_y = cyv != yz;
  L.tx = zs * cxv;
  L.ty = zs * cyv;
  const T fx = T(cam.fx), fy = T(cam.fy);
  L.jx = fx * L.inv_z;
  L.jx_z = fx * L.tx * L.inv_z * L.inv_z;
  L.jy = fy * L.inv_z;
  L.jy_z = fy * L.ty * L.inv_z * L.inv_z;
  for (int k = 0; k < 3; ++k) {
    L.jw0[k] = L.jx * T(cam.R[0][k]) - L.jx_z * T(cam.R[2][k]);
    L.jw1[k] = L.jy * T(cam.R[1][k]) - L.jy_z * T(cam.R[2][k]);
  }
  L.qnorm = std::sqrt(quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3]);
  for (int i = 0; i < 4; ++i) L.qn[i] = quat[i] / L.qnorm;
  const T w = L.qn[0], x = L.qn[1], y = L.qn[2], z = L.qn[3];
  const T xx = x * x, yy = y * y, zz = z * z, xy = x * y, xz2 = x * z, yz2 = y * z, wx = w * x, wy = w * y, wz = w * z;
  L.r[0][0] = 1 - 2 * (yy + zz); L.r[0][1] = 2 * (xy - wz); L.r[0][2] = 2 * (xz2 + wy);
  L.r[1][0] = 2 * (xy + wz); L.r[1][1] = 1 - 2 * (xx + zz); L.r[1][2] = 2 * (yz2 - wx);
  L.r[2][0] = 2 * (xz2 - wy); L.r[2][1] = 2 * (yz2 + wx); L.r[2][2] = 1 - 2 * (xx + yy);
  for (int j = 0; j < 3; ++j) {
    L.m0[j] = L.jw0[0] * L.r[0][j] + L.jw0[1] * L.r[1][j] + L.jw0[2] * L.r[2][j];
    L.m1[j] = L.jw1[0] * L.r[0][j] + L.jw1[1] * L.r[1][j] + L.jw1[2] * L.r[2][j];
    L.u0[j] = scale[j] * L.m0[j];
    L.u1[j] = scale[j] * L.m1[j];
  }
  L.a = L.u0[0] * L.u0[0] + L.u0[1] * L.u0[1] + L.u0[2] * L.u0[2] + T(EPS2D);
  L.b = L.u0[0] * L.u1[0] + L.u0[1] * L.u1[1] + L.u0[2] * L.u1[2];
  L.c = L.u1[0] * L.u1[0] + L.u1[1] * L.u1[1] + L.u1[2] * L.u1[2] + T(EPS2D);
  L.det = L.a * L.c - L.b * L.b;
  L.valid = L.valid && L.det > 0;
}

template <typename T>
void forward_impl(const Camera& cam, const T* means, const T* quats, const T* scales, int64_t N, T* means2d,
                  T* conics, T* depths, int32_t* radii, int32_t* rect) {
  const int n_tx = (cam.W + TILE - 1) / TILE, n_ty = (cam.H + TILE - 1) / TILE;
  parallel_chunks(N, [&](int64_t lo, int64_t hi) {
    Local<T> L;
    for (int64_t i = lo; i < hi; ++i) {
      compute_local(cam, means + 3 * i, quats + 4 * i, scales + 3 * i, L);
      const T zs = L.z > T(cam.near) ? L.z : T(1);
      const T u = T(cam.fx) * L.x / zs + T(cam.cx), v = T(cam.fy) * L.y / zs + T(cam.cy);
      means2d[2 * i] = u;
      means2d[2 * i + 1] = v;
      depths[i] = L.z;
      const T ds = L.valid ? L.det : T(1);
      conics[3 * i] = L.c / ds;
      conics[3 * i + 1] = -L.b / ds;
      conics[3 * i + 2] = L.a / ds;
      T radius = 0;
      if (L.valid) {
        const T mid = T(0.5) * (L.a + L.c);
        const T lam = mid + std::sqrt(std::max(mid * mid - L.det, T(0.1)));
        radius = std::ceil(T(3) * std::sqrt(std::max(lam, T(0))));
      }
      const bool on_screen = (u + radius >= 0) && (u - radius <= T(cam.W - 1)) && (v + radius >= 0) &&
                             (v - radius <= T(cam.H - 1));
      if (!(on_screen && radius > 0)) radius = 0;
      auto clampt = [](T val, int hi_) { return std::min(std::max(val, T(0)), T(hi_)); };
      rect[4 * i] = int32_t(clampt(std::ceil((u - radius - T(TILE - 1)) / T(TILE)), n_tx - 1));
      rect[4 * i + 1] = int32_t(clampt(std::floor((u + radius) / T(TILE)), n_tx - 1));
      rect[4 * i + 2] = int32_t(clampt(std::ceil((v - radius - T(TILE - 1)) / T(TILE)), n_ty - 1));
      rect[4 * i + 3] = int32_t(clampt(std::floor((v + radius) / T(TILE)), n_ty - 1));
      radii[i] = int32_t(radius);
    }
  });
}

template <typename T>
void backward_impl(const Camera& cam, const T* means, const T* quats, const T* scales, int64_t N,
                   const T* g_means2d, const T* g_conics, const T* g_depths, T* g_means, T* g_quats, T* g_scales) {
  parallel_chunks(N, [&](int64_t lo, int64_t hi) {
    Local<T> L;
    for (int64_t i = lo; i < hi; ++i) {
      T* gm = g_means + 3 * i;
      T* gq = g_quats + 4 * i;
      T* gs = g_scales + 3 * i;
      compute_local(cam, means + 3 * i, quats + 4 * i, scales + 3 * i, L);
      if (!L.valid) {
        gm[0] = gm[1] = gm[2] = 0;
        gq[0] = gq[1] = gq[2] = gq[3] = 0;
        gs[0] = gs[1] = gs[2] = 0;
        continue;
      }
      const T gu = g_means2d[2 * i], gv = g_means2d[2 * i + 1];
      const T gc0 = g_conics[3 * i], gc1 = g_conics[3 * i + 1], gc2 = g_conics[3 * i + 2];
      // conic = (c, -b, a) / det, det = a c - b^2
      const T id = T(1) / L.det, id2 = id * id;
      const T a = L.a, b = L.b, c = L.c;
      const T ga = gc0 * (-c * c * id2) + gc1 * (b * c * id2) + gc2 * (id - a * c * id2);
      const T gb = gc0 * (2 * b * c * id2) + gc1 * (-id - 2 * b * b * id2) + gc2 * (2 * a * b * id2);
      const T gcc = gc0 * (id - c * a * id2) + gc1 * (b * a * id2) + gc2 * (-a * a * id2);
      T gM0[3], gM1[3];
      for (int j = 0; j < 3; ++j) {
        const T gu0 = 2 * ga * L.u0[j] + gb * L.u1[j];
        const T gu1 = gb * L.u0[j] + 2 * gcc * L.u1[j];
        gs[j] = gu0 * L.m0[j] + gu1 * L.m1[j];
        gM0[j] = gu0 * scales[3 * i + j];
        gM1[j] = gu1 * scales[3 * i + j];
      }
      T G[3][3], gjw0[3], gjw1[3];
      for (int k = 0; k < 3; ++k) {
        gjw0[k] = gM0[0] * L.r[k][0] + gM0[1] * L.r[k][1] + gM0[2] * L.r[k][2];
        gjw1[k] = gM1[0] * L.r[k][0] + gM1[1] * L.r[k][1] + gM1[2] * L.r[k][2];
        for (int j = 0; j < 3; ++j) G[k][j] = gM0[j] * L.jw0[k] + gM1[j] * L.jw1[k];
      }
      // rotation of the unit quaternion, then through the normalisation
      const T w = L.qn[0], x = L.qn[1], y = L.qn[2], z = L.qn[3];
      T gqn[4];
      gqn[0] = 2 * (-z * G[0][1] + y * G[0][2] + z * G[1][0] - x * G[1][2] - y * G[2][0] + x * G[2][1]);
      gqn[1] = 2 * (y * G[0][1] + z * G[0][2] + y * G[1][0] - 2 * x * G[1][1] - w * G[1][2] + z * G[2][0] +
                    w * G[2][1] - 2 * x * G[2][2]);
      gqn[2] = 2 * (-2 * y * G[0][0] + x * G[0][1] + w * G[0][2] + x * G[1][0] + z * G[1][2] - w * G[2][0] +
                    z * G[2][1] - 2 * y * G[2][2]);
      gqn[3] = 2 * (-2 * z * G[0][0] - w * G[0][1] + x * G[0][2] + w * G[1][0] - 2 * z * G[1][1] + y * G[1][2] +
                    x * G[2][0] + y * G[2][1]);
      const T dot = gqn[0] * L.qn[0] + gqn[1] * L.qn[1] + gqn[2] * L.qn[2] + gqn[3] * L.qn[3];
      for (int k = 0; k < 4; ++k) gq[k] = (gqn[k] - L.qn[k] * dot) / L.qnorm;
      // the Jacobian J W: jw0 = jx R0 - jx_z R2, jw1 = jy R1 - jy_z R2
      T gjx = 0, gjxz = 0, gjy = 0, gjyz = 0;
      for (int k = 0; k < 3; ++k) {
        gjx += gjw0[k] * T(cam.R[0][k]);
        gjxz -= gjw0[k] * T(cam.R[2][k]);
        gjy += gjw1[k] * T(cam.R[1][k]);
        gjyz -= gjw1[k] * T(cam.R[2][k]);
      }
      const T fx = T(cam.fx), fy = T(cam.fy), iz = L.inv_z;
      T g_inv_z = gjx * fx + gjxz * fx * L.tx * 2 * iz + gjy * fy + gjyz * fy * L.ty * 2 * iz;
      const T gtx = gjxz * fx * iz * iz, gty = gjyz * fy * iz * iz;
      T gx = 0, gy = 0, gz = 0;
      // tx = z * clamp(x / z): x where unclamped, z * limit where clamped
      if (L.clamp_x) gz += gtx * (L.tx * iz); else gx += gtx;
      if (L.clamp_y) gz += gty * (L.ty * iz); else gy += gty;
      gz += -g_inv_z * iz * iz;
      // u = fx x / z + cx, v = fy y / z + cy
      gx += gu * fx * iz;
      gy += gv * fy * iz;
      gz += -(gu * fx * L.x + gv * fy * L.y) * iz * iz;
      gz += g_depths[i];
      for (int j = 0; j < 3; ++j) gm[j] = T(cam.R[0][j]) * gx + T(cam.R[1][j]) * gy + T(cam.R[2][j]) * gz;
    }
  });
}

// ---- The batched kernel --------------------------------------------------------------------
// Gaussians go through in batches of one vector register of lanes (AVX-512: 16 float, 8 double;
// AVX2: 8, 4): each lane runs the expressions of the per-Gaussian kernel above, in the same order,
// with the branches turned into selects; the batch is gathered from and scattered to the [N, k]
// layouts. GCC fuses a * b + c here where it fused it in the per-Gaussian kernel (the first product
// of a sum, in statement order), except in J W's rows for float (compute_batch), where the scalar
// kernel's basic-block vectoriser grouped the sums differently; those are spelt out. Checked bit for
// bit against the per-Gaussian kernel, float32 and float64, forward and backward, under rotated
// cameras (tests/raster/test_project_ext.py), in this project's -march=native build (AVX-512) and
// in -march=x86-64-v3 (AVX2 + FMA) and -march=x86-64 (no FMA) builds of both kernels. Another
// compiler or target may fuse otherwise: the test says so there.

// sqrt, ceil and floor lane by lane: one AVX-512 instruction, or two AVX ones on 256-bit halves,
// else per lane (all exact, so every path gives the same bits)
#if defined(__AVX512F__)
template <typename V>
inline V vsqrt(V a) {
  if constexpr (sizeof(a[0]) == 4) return (V)_mm512_sqrt_ps((__m512)a);
  else return (V)_mm512_sqrt_pd((__m512d)a);
}
template <typename V>
inline V vceil(V a) {
  if constexpr (sizeof(a[0]) == 4) return (V)_mm512_roundscale_ps((__m512)a, _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC);
  else return (V)_mm512_roundscale_pd((__m512d)a, _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC);
}
template <typename V>
inline V vfloor(V a) {
  if constexpr (sizeof(a[0]) == 4) return (V)_mm512_roundscale_ps((__m512)a, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
  else return (V)_mm512_roundscale_pd((__m512d)a, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
}
#elif defined(__AVX__)
template <int OP, typename V>
inline V halves(V a) {  // OP 0: sqrt, 1: ceil, 2: floor, on each 256-bit half
  for (size_t h = 0; h < sizeof(V); h += 32) {
    char* p = reinterpret_cast<char*>(&a) + h;
    if constexpr (sizeof(a[0]) == 4) {
      __m256 x = _mm256_loadu_ps(reinterpret_cast<float*>(p));
      x = OP == 0 ? _mm256_sqrt_ps(x) : OP == 1 ? _mm256_round_ps(x, _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC)
                                                : _mm256_round_ps(x, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
      _mm256_storeu_ps(reinterpret_cast<float*>(p), x);
    } else {
      __m256d x = _mm256_loadu_pd(reinterpret_cast<double*>(p));
      x = OP == 0 ? _mm256_sqrt_pd(x) : OP == 1 ? _mm256_round_pd(x, _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC)
                                                : _mm256_round_pd(x, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
      _mm256_storeu_pd(reinterpret_cast<double*>(p), x);
    }
  }
  return a;
}
template <typename V>
inline V vsqrt(V a) { return halves<0>(a); }
template <typename V>
inline V vceil(V a) { return halves<1>(a); }
template <typename V>
inline V vfloor(V a) { return halves<2>(a); }
#else
template <typename V>
inline V vsqrt(V a) {
  for (int l = 0; l < int(sizeof(V) / sizeof(a[0])); ++l) a[l] = std::sqrt(a[l]);
  return a;
}
template <typename V>
inline V vceil(V a) {
  for (int l = 0; l < int(sizeof(V) / sizeof(a[0])); ++l) a[l] = std::ceil(a[l]);
  return a;
}
template <typename V>
inline V vfloor(V a) {
  for (int l = 0; l < int(sizeof(V) / sizeof(a[0])); ++l) a[l] = std::floor(a[l]);
  return a;
}
#endif
// std::max / std::min lane by lane (the same NaN behaviour: the first argument unless the comparison holds)
template <typename V>
inline V vmax(V a, V b) { return a < b ? b : a; }
template <typename V>
inline V vmin(V a, V b) { return b < a ? b : a; }

// rows [i0, i0 + n) of the [N, COLS] array p as COLS lane vectors (lanes past n repeat row
// i0 + n - 1); a null p reads as zeros
template <int COLS, typename T>
inline void gather(const T* p, int64_t i0, int n, typename Lanes<T>::V* out) {
  constexpr int NL = Lanes<T>::N;
  if (!p) {
    for (int j = 0; j < COLS; ++j) out[j] = typename Lanes<T>::V{};
    return;
  }
  T buf[COLS][NL];
  for (int l = 0; l < NL; ++l) {
    const T* row = p + COLS * (i0 + std::min(l, n - 1));
    for (int j = 0; j < COLS; ++j) buf[j][l] = row[j];
  }
  std::memcpy(out, buf, sizeof(buf));
}
template <int COLS, typename T>
inline void scatter(T* p, int64_t i0, int n, const typename Lanes<T>::V* in) {
  for (int l = 0; l < n; ++l)
    for (int j = 0; j < COLS; ++j) p[COLS * (i0 + l) + j] = in[j][l];
}


// Everything the backward needs of a batch of Gaussians, recomputed from the inputs (cheaper than storing).
template <typename T>
struct LocalB {
  typedef typename Lanes<T>::V V;
  typedef typename Lanes<T>::M M;
  V x, y, z, inv_z, tx, ty, jx, jx_z, jy, jy_z;
  M clamp_x, clamp_y, valid;
  V qn[4], qnorm, r[3][3], jw0[3], jw1[3], m0[3], m1[3], u0[3], u1[3], a, b, c, det;
};

// Not inlined, as compute_local is not in the per-Gaussian kernel's build: inlined, its products
// could fuse into the callers' sums (GCC inlined it for double on -march=x86-64-v3, and the
// backward's float64 gradients then differed in the last bits).
template <typename T>
__attribute__((noinline)) void compute_batch(const Camera& cam, const typename Lanes<T>::V* m,
                                             const typename Lanes<T>::V* quat, const typename Lanes<T>::V* scale,
                                             LocalB<T>& L) {
  typedef typename Lanes<T>::V V;
  const V one = V{} + T(1);
  V p[3];
  for (int i = 0; i < 3; ++i) p[i] = T(cam.R[i][0]) * m[0] + T(cam.R[i][1]) * m[1] + T(cam.R[i][2]) * m[2] + T(cam.t[i]);
  L.x = p[0];
  L.y = p[1];
  L.z = p[2];
  L.valid = L.z > T(cam.near);
  const V zs = L.valid ? L.z : one;
  L.inv_z = T(1) / zs;
  const V xz = L.x / zs, yz = L.y / zs;
  const V cxv = vmin(vmax(xz, V{} + T(-cam.lim_x_neg)), V{} + T(cam.lim_x_pos));
  const V cyv = vmin(vmax(yz, V{} + T(-cam.lim_y_neg)), V{} + T(cam.lim_y_pos));
  L.clamp_x = cxv != xz;
  L.clamp_y = cyv != yz;
  L.tx = zs * cxv;
  L.ty = zs * cyv;
  const T fx = T(cam.fx), fy = T(cam.fy);
  L.jx = fx * L.inv_z;
  L.jx_z = fx * L.tx * L.inv_z * L.inv_z;
  L.jy = fy * L.inv_z;
  L.jy_z = fy * L.ty * L.inv_z * L.inv_z;
  // J W's rows. The scalar kernel's compiler fused these differently for float: its basic-block
  // vectoriser put jw0[0..2] and jw1[0] in one 4-lane group and fused the R[2] product there
  // (jx R0 rounded), and jw1[1..2] in a 2-lane group fusing the jy R1 product; for double it fused
  // the first product everywhere (read off its gimple; a plain loop here fuses the first product).
  for (int k = 0; k < 3; ++k) {
    if constexpr (sizeof(T) == 4) {
      L.jw0[k] = rounded(L.jx * T(cam.R[0][k])) - L.jx_z * T(cam.R[2][k]);
      if (k == 0) L.jw1[k] = rounded(L.jy * T(cam.R[1][k])) - L.jy_z * T(cam.R[2][k]);
      else L.jw1[k] = L.jy * T(cam.R[1][k]) - L.jy_z * T(cam.R[2][k]);
    } else {
      L.jw0[k] = L.jx * T(cam.R[0][k]) - L.jx_z * T(cam.R[2][k]);
      L.jw1[k] = L.jy * T(cam.R[1][k]) - L.jy_z * T(cam.R[2][k]);
    }
  }
  L.qnorm = vsqrt(quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3]);
  for (int i = 0; i < 4; ++i) L.qn[i] = quat[i] / L.qnorm;
  const V w = L.qn[0], x = L.qn[1], y = L.qn[2], z = L.qn[3];
  const V xx = x * x, yy = y * y, zz = z * z, xy = x * y, xz2 = x * z, yz2 = y * z, wx = w * x, wy = w * y, wz = w * z;
  L.r[0][0] = T(1) - T(2) * (yy + zz); L.r[0][1] = T(2) * (xy - wz); L.r[0][2] = T(2) * (xz2 + wy);
  L.r[1][0] = T(2) * (xy + wz); L.r[1][1] = T(1) - T(2) * (xx + zz); L.r[1][2] = T(2) * (yz2 - wx);
  L.r[2][0] = T(2) * (xz2 - wy); L.r[2][1] = T(2) * (yz2 + wx); L.r[2][2] = T(1) - T(2) * (xx + yy);
  for (int j = 0; j < 3; ++j) {
    L.m0[j] = L.jw0[0] * L.r[0][j] + L.jw0[1] * L.r[1][j] + L.jw0[2] * L.r[2][j];
    L.m1[j] = L.jw1[0] * L.r[0][j] + L.jw1[1] * L.r[1][j] + L.jw1[2] * L.r[2][j];
    L.u0[j] = scale[j] * L.m0[j];
    L.u1[j] = scale[j] * L.m1[j];
  }
  L.a = L.u0[0] * L.u0[0] + L.u0[1] * L.u0[1] + L.u0[2] * L.u0[2] + T(EPS2D);
  L.b = L.u0[0] * L.u1[0] + L.u0[1] * L.u1[1] + L.u0[2] * L.u1[2];
  L.c = L.u1[0] * L.u1[0] + L.u1[1] * L.u1[1] + L.u1[2] * L.u1[2] + T(EPS2D);
  L.det = L.a * L.c - L.b * L.b;
  L.valid = L.valid & (L.det > T(0));
}

template <typename T>
void forward_batched(const Camera& cam, const T* means, const T* quats, const T* scales, int64_t N, T* means2d,
                  T* conics, T* depths, int32_t* radii, int32_t* rect) {
  typedef typename Lanes<T>::V V;
  typedef typename Lanes<T>::M M;
  constexpr int NL = Lanes<T>::N;
  const int n_tx = (cam.W + TILE - 1) / TILE, n_ty = (cam.H + TILE - 1) / TILE;
  parallel_chunks(N, [&](int64_t lo, int64_t hi) {
    LocalB<T> L;
    V m[3], q[4], sc[3];
    for (int64_t i0 = lo; i0 < hi; i0 += NL) {
      const int n = int(std::min<int64_t>(NL, hi - i0));
      gather<3>(means, i0, n, m);
      gather<4>(quats, i0, n, q);
      gather<3>(scales, i0, n, sc);
      compute_batch<T>(cam, m, q, sc, L);
      const V zero = V{}, one = V{} + T(1);
      const V zs = L.z > T(cam.near) ? L.z : one;
      const V uv[2] = {T(cam.fx) * L.x / zs + T(cam.cx), T(cam.fy) * L.y / zs + T(cam.cy)};
      const V u = uv[0], v = uv[1];
      const V ds = L.valid ? L.det : one;
      const V cn[3] = {L.c / ds, -L.b / ds, L.a / ds};
      const V mid = T(0.5) * (L.a + L.c);
      const V lam = mid + vsqrt(vmax(mid * mid - L.det, V{} + T(0.1)));
      V radius = L.valid ? vceil(T(3) * vsqrt(vmax(lam, zero))) : zero;
      const M on_screen = (u + radius >= T(0)) & (u - radius <= T(cam.W - 1)) & (v + radius >= T(0)) &
                          (v - radius <= T(cam.H - 1));
      radius = (on_screen & (radius > T(0))) ? radius : zero;
      auto clampt = [&](V val, int hi_) { return vmin(vmax(val, zero), V{} + T(hi_)); };
      const V rc[4] = {clampt(vceil((u - radius - T(TILE - 1)) / T(TILE)), n_tx - 1),
                       clampt(vfloor((u + radius) / T(TILE)), n_tx - 1),
                       clampt(vceil((v - radius - T(TILE - 1)) / T(TILE)), n_ty - 1),
                       clampt(vfloor((v + radius) / T(TILE)), n_ty - 1)};
      scatter<2>(means2d, i0, n, uv);
      scatter<1>(depths, i0, n, &L.z);
      scatter<3>(conics, i0, n, cn);
      for (int l = 0; l < n; ++l) {
        const int64_t i = i0 + l;
        for (int j = 0; j < 4; ++j) rect[4 * i + j] = int32_t(rc[j][l]);
        radii[i] = int32_t(radius[l]);
      }
    }
  });
}

template <typename T>
void backward_batched(const Camera& cam, const T* means, const T* quats, const T* scales, int64_t N,
                   const T* g_means2d, const T* g_conics, const T* g_depths, T* g_means, T* g_quats, T* g_scales) {
  typedef typename Lanes<T>::V V;
  constexpr int NL = Lanes<T>::N;
  parallel_chunks(N, [&](int64_t lo, int64_t hi) {
    LocalB<T> L;
    V m[3], qq[4], sc[3], gm2[2], gcn[3], gdep;
    for (int64_t i0 = lo; i0 < hi; i0 += NL) {
      const int n = int(std::min<int64_t>(NL, hi - i0));
      gather<3>(means, i0, n, m);
      gather<4>(quats, i0, n, qq);
      gather<3>(scales, i0, n, sc);
      gather<2>(g_means2d, i0, n, gm2);
      gather<3>(g_conics, i0, n, gcn);
      gather<1>(g_depths, i0, n, &gdep);
      compute_batch<T>(cam, m, qq, sc, L);
      const V gu = gm2[0], gv = gm2[1];
      const V gc0 = gcn[0], gc1 = gcn[1], gc2 = gcn[2];
      // conic = (c, -b, a) / det, det = a c - b^2
      const V id = T(1) / L.det, id2 = id * id;
      const V a = L.a, b = L.b, c = L.c;
      const V ga = gc0 * (-c * c * id2) + gc1 * (b * c * id2) + gc2 * (id - a * c * id2);
      const V gb = gc0 * (T(2) * b * c * id2) + gc1 * (-id - T(2) * b * b * id2) + gc2 * (T(2) * a * b * id2);
      const V gcc = gc0 * (id - c * a * id2) + gc1 * (b * a * id2) + gc2 * (-a * a * id2);
      V gM0[3], gM1[3], gs[3];
      for (int j = 0; j < 3; ++j) {
        const V gu0 = T(2) * ga * L.u0[j] + gb * L.u1[j];
        const V gu1 = gb * L.u0[j] + T(2) * gcc * L.u1[j];
        gs[j] = gu0 * L.m0[j] + gu1 * L.m1[j];
        gM0[j] = gu0 * sc[j];
        gM1[j] = gu1 * sc[j];
      }
      V G[3][3], gjw0[3], gjw1[3];
      for (int k = 0; k < 3; ++k) {
        gjw0[k] = gM0[0] * L.r[k][0] + gM0[1] * L.r[k][1] + gM0[2] * L.r[k][2];
        gjw1[k] = gM1[0] * L.r[k][0] + gM1[1] * L.r[k][1] + gM1[2] * L.r[k][2];
        for (int j = 0; j < 3; ++j) G[k][j] = gM0[j] * L.jw0[k] + gM1[j] * L.jw1[k];
      }
      // rotation of the unit quaternion, then through the normalisation
      const V w = L.qn[0], x = L.qn[1], y = L.qn[2], z = L.qn[3];
      V gqn[4], gq[4];
      gqn[0] = T(2) * (-z * G[0][1] + y * G[0][2] + z * G[1][0] - x * G[1][2] - y * G[2][0] + x * G[2][1]);
      gqn[1] = T(2) * (y * G[0][1] + z * G[0][2] + y * G[1][0] - T(2) * x * G[1][1] - w * G[1][2] + z * G[2][0] +
                       w * G[2][1] - T(2) * x * G[2][2]);
      gqn[2] = T(2) * (-T(2) * y * G[0][0] + x * G[0][1] + w * G[0][2] + x * G[1][0] + z * G[1][2] - w * G[2][0] +
                       z * G[2][1] - T(2) * y * G[2][2]);
      gqn[3] = T(2) * (-T(2) * z * G[0][0] - w * G[0][1] + x * G[0][2] + w * G[1][0] - T(2) * z * G[1][1] +
                       y * G[1][2] + x * G[2][0] + y * G[2][1]);
      const V dot = gqn[0] * L.qn[0] + gqn[1] * L.qn[1] + gqn[2] * L.qn[2] + gqn[3] * L.qn[3];
      for (int k = 0; k < 4; ++k) gq[k] = (gqn[k] - L.qn[k] * dot) / L.qnorm;
      // the Jacobian J W: jw0 = jx R0 - jx_z R2, jw1 = jy R1 - jy_z R2
      V gjx = V{}, gjxz = V{}, gjy = V{}, gjyz = V{};
      for (int k = 0; k < 3; ++k) {
        gjx += gjw0[k] * T(cam.R[0][k]);
        gjxz -= gjw0[k] * T(cam.R[2][k]);
        gjy += gjw1[k] * T(cam.R[1][k]);
        gjyz -= gjw1[k] * T(cam.R[2][k]);
      }
      const T fx = T(cam.fx), fy = T(cam.fy);
      const V iz = L.inv_z;
      V g_inv_z = gjx * fx + gjxz * fx * L.tx * T(2) * iz + gjy * fy + gjyz * fy * L.ty * T(2) * iz;
      const V gtx = gjxz * fx * iz * iz, gty = gjyz * fy * iz * iz;
      V gx = V{}, gy = V{}, gz = V{};
      // tx = z * clamp(x / z): x where unclamped, z * limit where clamped
      gz = L.clamp_x ? gz + gtx * (L.tx * iz) : gz;
      gx = L.clamp_x ? gx : gx + gtx;
      gz = L.clamp_y ? gz + gty * (L.ty * iz) : gz;
      gy = L.clamp_y ? gy : gy + gty;
      gz += -g_inv_z * iz * iz;
      // u = fx x / z + cx, v = fy y / z + cy
      gx += gu * fx * iz;
      gy += gv * fy * iz;
      gz += -(gu * fx * L.x + gv * fy * L.y) * iz * iz;
      gz += gdep;
      V gm[3];
      for (int j = 0; j < 3; ++j) gm[j] = T(cam.R[0][j]) * gx + T(cam.R[1][j]) * gy + T(cam.R[2][j]) * gz;
      // a culled Gaussian gets a zero gradient
      const V zero = V{};
      for (int j = 0; j < 3; ++j) {
        gm[j] = L.valid ? gm[j] : zero;
        gs[j] = L.valid ? gs[j] : zero;
      }
      for (int k = 0; k < 4; ++k) gq[k] = L.valid ? gq[k] : zero;
      scatter<3>(g_means, i0, n, gm);
      scatter<4>(g_quats, i0, n, gq);
      scatter<3>(g_scales, i0, n, gs);
    }
  });
}

void check_input(const at::Tensor& t, const char* name, int64_t N, int64_t cols) {
  TORCH_CHECK(!t.is_cuda(), "project ext: ", name, " must be a CPU tensor");
  TORCH_CHECK(t.is_contiguous(), "project ext: ", name, " must be contiguous");
  TORCH_CHECK(t.dim() == 2 && t.size(0) == N && t.size(1) == cols, "project ext: ", name, " must be [N, ", cols, "]");
}

}  // namespace

template <bool BATCHED>
std::vector<at::Tensor> project_forward(at::Tensor means, at::Tensor quats, at::Tensor scales, at::Tensor viewmat,
                                        at::Tensor K, int64_t W, int64_t H, double near) {
  const int64_t N = means.size(0);
  check_input(means, "means", N, 3);
  check_input(quats, "quats", N, 4);
  check_input(scales, "scales", N, 3);
  TORCH_CHECK(quats.scalar_type() == means.scalar_type() && scales.scalar_type() == means.scalar_type(),
              "project ext: means, quats and scales must share a dtype");
  const Camera cam = make_camera(viewmat, K, W, H, near);
  auto opts = means.options();
  auto means2d = at::empty({N, 2}, opts);
  auto conics = at::empty({N, 3}, opts);
  auto depths = at::empty({N}, opts);
  auto radii = at::empty({N}, opts.dtype(at::kInt));
  auto rect = at::empty({N, 4}, opts.dtype(at::kInt));
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_forward", [&] {
    auto kernel = BATCHED ? forward_batched<scalar_t> : forward_impl<scalar_t>;
    kernel(cam, means.data_ptr<scalar_t>(), quats.data_ptr<scalar_t>(), scales.data_ptr<scalar_t>(), N,
           means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(), depths.data_ptr<scalar_t>(),
           radii.data_ptr<int32_t>(), rect.data_ptr<int32_t>());
  });
  return {means2d, conics, depths, radii, rect};
}

template <bool BATCHED>
std::vector<at::Tensor> project_backward(at::Tensor means, at::Tensor quats, at::Tensor scales, at::Tensor viewmat,
                                         at::Tensor K, int64_t W, int64_t H, double near, at::Tensor g_means2d,
                                         at::Tensor g_conics, at::Tensor g_depths) {
  const int64_t N = means.size(0);
  const Camera cam = make_camera(viewmat, K, W, H, near);
  auto dt = means.scalar_type();
  auto gm2 = g_means2d.to(dt).contiguous(), gc = g_conics.to(dt).contiguous(), gd = g_depths.to(dt).contiguous();
  auto g_means = at::empty_like(means), g_quats = at::empty_like(quats), g_scales = at::empty_like(scales);
  AT_DISPATCH_FLOATING_TYPES(dt, "project_backward", [&] {
    auto kernel = BATCHED ? backward_batched<scalar_t> : backward_impl<scalar_t>;
    kernel(cam, means.data_ptr<scalar_t>(), quats.data_ptr<scalar_t>(), scales.data_ptr<scalar_t>(), N,
           gm2.data_ptr<scalar_t>(), gc.data_ptr<scalar_t>(), gd.data_ptr<scalar_t>(), g_means.data_ptr<scalar_t>(),
           g_quats.data_ptr<scalar_t>(), g_scales.data_ptr<scalar_t>());
  });
  return {g_means, g_quats, g_scales};
}

// forward / backward: the batched kernel; forward_single / backward_single: the per-Gaussian one
// (what the batched kernel must equal bit for bit: tests/raster/test_project_ext.py)
TORCH_LIBRARY(econsg_project, m) {
  m.def("forward", &project_forward<true>);
  m.def("backward", &project_backward<true>);
  m.def("forward_single", &project_forward<false>);
  m.def("backward_single", &project_backward<false>);
}
