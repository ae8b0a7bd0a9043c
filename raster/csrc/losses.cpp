// The 3DGS photometric loss on the CPU, fused: forward and exact backward of
//   loss = (1 - lambda) * mean|x - y| + lambda * (1 - mean SSIM(x, y))
// with the same maths as gaussians/losses.py: an 11-tap gaussian window (sigma 1.5) applied as a
// separable blur with zero padding, C1 = 0.01^2, C2 = 0.03^2. Images are [B, H, W, C] contiguous
// (x = pred, y = target); each image is blurred on its own. Only pred gets a gradient.
//
// Forward blurs the five moments (x, y, xx, yy, xy) row by row: a vertical pass over 11 input rows
// into a zero-padded row buffer, then a horizontal pass (taps C elements apart in the interleaved
// row). When a gradient is wanted it also stores, per element, d loss / d (mu_x, E[xx], E[xy]);
// backward blurs those three maps (the window is symmetric, so the blur is its own adjoint) and
//   d loss / d x = blur(g_mu) + 2 x blur(g_xx) + y blur(g_xy) + (1 - lambda) / N sign(x - y).
// Sums are accumulated per row in double and added in row order, so the result does not depend on
// the number of threads. Registered as torch.ops.econsg_losses.{photometric_forward,
// photometric_backward, field_forward} (the shared library also holds econsg_raster from
// rasterize.cpp); field_forward is the semantic field's loss, below.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "threads.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <thread>
#include <tuple>
#include <vector>

namespace {

constexpr int WIN = 11;
constexpr int RAD = WIN / 2;
constexpr double SIGMA = 1.5;
constexpr double C1 = 0.01 * 0.01;
constexpr double C2 = 0.03 * 0.03;
// Elements per thread below which extra threads cost more (start, join) than they save; a
// 160x120x3 image runs on two (threads.h's parallel_chunks, the same trade).
constexpr int64_t MIN_ELEMS_PER_THREAD = 16384;

// Plain threads, not OpenMP (idle OpenMP workers spin on a shared CPU): threads.h.
using econsg::run_threads;

int pick_threads(int64_t rows, int64_t elems) {
  const int64_t by_work = std::max<int64_t>(1, elems / MIN_ELEMS_PER_THREAD);
  return int(std::max<int64_t>(1, std::min<int64_t>({int64_t(at::get_num_threads()), by_work, rows})));
}

template <typename T>
void window(T* g) {
  double w[WIN], s = 0.0;
  for (int k = 0; k < WIN; ++k) {
    const double x = k - RAD;
    w[k] = std::exp(-(x * x) / (2.0 * SIGMA * SIGMA));
    s += w[k];
  }
  for (int k = 0; k < WIN; ++k) g[k] = T(w[k] / s);
}

// out[j] = sum_k g[k] * pad[j + k * C] for j < n: the horizontal pass on a row padded by RAD * C
// zeros on both sides.
template <typename T>
inline void hblur(const T* __restrict pad, const T* __restrict g, int C, int n, T* __restrict out) {
  for (int j = 0; j < n; ++j) out[j] = g[0] * pad[j];
  for (int k = 1; k < WIN; ++k) {
    const T gk = g[k];
    const T* __restrict p = pad + k * C;
    for (int j = 0; j < n; ++j) out[j] += gk * p[j];
  }
}

// Vertical pass of the five moments (x, y, xx, yy, xy) of output row h (of H) into row buffers.
template <typename T>
void vpass_moments(const T* __restrict x, const T* __restrict y, const T* __restrict g, int h, int H, int n,
                   T* __restrict px, T* __restrict py, T* __restrict pxx, T* __restrict pyy, T* __restrict pxy) {
  for (int j = 0; j < n; ++j) px[j] = py[j] = pxx[j] = pyy[j] = pxy[j] = T(0);
  const int k0 = std::max(0, RAD - h), k1 = std::min(WIN, H + RAD - h);
  for (int k = k0; k < k1; ++k) {
    const T gk = g[k];
    const T* __restrict xr = x + int64_t(h + k - RAD) * n;
    const T* __restrict yr = y + int64_t(h + k - RAD) * n;
    for (int j = 0; j < n; ++j) {
      const T xv = xr[j], yv = yr[j], gx = gk * xv, gy = gk * yv;
      px[j] += gx;
      py[j] += gy;
      pxx[j] += gx * xv;
      pyy[j] += gy * yv;
      pxy[j] += gx * yv;
    }
  }
}

// Vertical pass of the three backward maps of output row h into row buffers.
template <typename T>
void vpass_maps(const T* __restrict m0, const T* __restrict m1, const T* __restrict m2, const T* __restrict g,
                int h, int H, int n, T* __restrict p0, T* __restrict p1, T* __restrict p2) {
  for (int j = 0; j < n; ++j) p0[j] = p1[j] = p2[j] = T(0);
  const int k0 = std::max(0, RAD - h), k1 = std::min(WIN, H + RAD - h);
  for (int k = k0; k < k1; ++k) {
    const T gk = g[k];
    const int64_t o = int64_t(h + k - RAD) * n;
    for (int j = 0; j < n; ++j) {
      p0[j] += gk * m0[o + j];
      p1[j] += gk * m1[o + j];
      p2[j] += gk * m2[o + j];
    }
  }
}

// Per element of a row: SSIM, |x - y| and, with GRAD, d loss / d (mu_x, E[xx], E[xy]) (scale is
// d loss / d SSIM of one element, -lambda / N).
template <typename T, bool GRAD>
void ssim_row(const T* __restrict mx, const T* __restrict my, const T* __restrict exx, const T* __restrict eyy,
              const T* __restrict exy, const T* __restrict x, const T* __restrict y, T scale, int n,
              T* __restrict ssim, T* __restrict adiff, T* __restrict gmu, T* __restrict gxx, T* __restrict gxy) {
  const T c1 = T(C1), c2 = T(C2);
  for (int j = 0; j < n; ++j) {
    const T ux = mx[j], uy = my[j];
    const T uxy = ux * uy;
    const T a1 = T(2) * uxy + c1;
    const T a2 = T(2) * (exy[j] - uxy) + c2;
    const T b1 = ux * ux + uy * uy + c1;
    const T b2 = (exx[j] - ux * ux) + (eyy[j] - uy * uy) + c2;
    const T inv_den = T(1) / (b1 * b2);
    const T s = a1 * a2 * inv_den;
    ssim[j] = s;
    adiff[j] = std::abs(x[j] - y[j]);
    if (GRAD) {
      // S = a1 a2 / (b1 b2): dS/dmu_x = 2 uy (a2 - a1) / den + 2 ux (S / b2 - S / b1)
      const T s_den = s * inv_den;
      const T s_b2 = s_den * b1, s_b1 = s_den * b2;
      gmu[j] = scale * (T(2) * uy * (a2 - a1) * inv_den + T(2) * ux * (s_b2 - s_b1));
      gxx[j] = -scale * s_b2;
      gxy[j] = scale * T(2) * a1 * inv_den;
    }
  }
}

// d loss / d x of a row from the blurred maps; sign(0) = 0, as autograd's abs.
template <typename T>
void grad_row(const T* __restrict x, const T* __restrict y, const T* __restrict bmu, const T* __restrict bxx,
              const T* __restrict bxy, T grad, T l1_scale, int n, T* __restrict dx) {
  for (int j = 0; j < n; ++j) {
    const T d = x[j] - y[j];
    const T sgn = d > T(0) ? T(1) : (d < T(0) ? T(-1) : T(0));
    dx[j] = grad * (bmu[j] + T(2) * x[j] * bxx[j] + y[j] * bxy[j] + l1_scale * sgn);
  }
}

// Sum in double with 8 interleaved partial sums (vectorizable, fixed order: deterministic).
template <typename T>
inline double sum_double(const T* __restrict v, int n) {
  double acc[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  int j = 0;
  for (; j + 8 <= n; j += 8)
    for (int l = 0; l < 8; ++l) acc[l] += double(v[j + l]);
  for (; j < n; ++j) acc[j & 7] += double(v[j]);
  return ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
}

template <typename T>
void forward_impl(const T* x, const T* y, int64_t B, int H, int W, int C, T lam, bool need_grad,
                  T* maps /* [3, B, H, W, C]: d loss / d (mu_x, E[xx], E[xy]) */, double* row_abs,
                  double* row_ssim) {
  T g[WIN];
  window(g);
  const int n = W * C;
  const int64_t rows = B * H, N = rows * n, plane = N;
  const T scale = -lam / T(double(N));  // d loss / d SSIM of one element
  const int nt = pick_threads(rows, N);
  run_threads(nt, [&](int t) {
    const int64_t r0 = rows * t / nt, r1 = rows * (t + 1) / nt;
    const int padn = n + 2 * RAD * C;
    std::vector<T> buf(size_t(5) * padn, T(0)), out(size_t(7) * n);
    T* __restrict px = buf.data() + RAD * C;
    T* __restrict py = px + padn;
    T* __restrict pxx = py + padn;
    T* __restrict pyy = pxx + padn;
    T* __restrict pxy = pyy + padn;
    T* __restrict mx = out.data();
    T* __restrict my = mx + n;
    T* __restrict exx = my + n;
    T* __restrict eyy = exx + n;
    T* __restrict exy = eyy + n;
    T* __restrict ssim = exy + n;  // per-element SSIM and |x - y| of the row
    T* __restrict adiff = ssim + n;
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t b = r / H;
      const int h = int(r % H);
      const T* xb = x + b * H * n;
      const T* yb = y + b * H * n;
      // vertical pass of the five moments into the padded row buffers
      vpass_moments(xb, yb, g, h, H, n, px, py, pxx, pyy, pxy);
      hblur(px - RAD * C, g, C, n, mx);
      hblur(py - RAD * C, g, C, n, my);
      hblur(pxx - RAD * C, g, C, n, exx);
      hblur(pyy - RAD * C, g, C, n, eyy);
      hblur(pxy - RAD * C, g, C, n, exy);
      const T* __restrict xr = xb + int64_t(h) * n;
      const T* __restrict yr = yb + int64_t(h) * n;
      T* __restrict gmu = need_grad ? maps + r * n : nullptr;  // written only when need_grad
      T* __restrict gxx = need_grad ? gmu + plane : nullptr;
      T* __restrict gxy = need_grad ? gxx + plane : nullptr;
      if (need_grad)
        ssim_row<T, true>(mx, my, exx, eyy, exy, xr, yr, scale, n, ssim, adiff, gmu, gxx, gxy);
      else
        ssim_row<T, false>(mx, my, exx, eyy, exy, xr, yr, scale, n, ssim, adiff, gmu, gxx, gxy);
      const double sum_ssim = sum_double(ssim, n), sum_abs = sum_double(adiff, n);
      row_abs[r] = sum_abs;
      row_ssim[r] = sum_ssim;
    }
  });
}

template <typename T>
void backward_impl(const T* x, const T* y, const T* maps, int64_t B, int H, int W, int C, T lam, T grad,
                   T* dx) {
  T g[WIN];
  window(g);
  const int n = W * C;
  const int64_t rows = B * H, N = rows * n, plane = N;
  const T l1_scale = (T(1) - lam) / T(double(N));
  const int nt = pick_threads(rows, N);
  run_threads(nt, [&](int t) {
    const int64_t r0 = rows * t / nt, r1 = rows * (t + 1) / nt;
    const int padn = n + 2 * RAD * C;
    std::vector<T> buf(size_t(3) * padn, T(0)), out(size_t(3) * n);
    T* __restrict pmu = buf.data() + RAD * C;
    T* __restrict pxx = pmu + padn;
    T* __restrict pxy = pxx + padn;
    T* __restrict bmu = out.data();
    T* __restrict bxx = bmu + n;
    T* __restrict bxy = bxx + n;
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t b = r / H;
      const int h = int(r % H);
      const T* mu_b = maps + b * H * n;
      vpass_maps(mu_b, mu_b + plane, mu_b + 2 * plane, g, h, H, n, pmu, pxx, pxy);
      hblur(pmu - RAD * C, g, C, n, bmu);
      hblur(pxx - RAD * C, g, C, n, bxx);
      hblur(pxy - RAD * C, g, C, n, bxy);
      const T* __restrict xr = x + r * n;
      const T* __restrict yr = y + r * n;
      T* __restrict dr = dx + r * n;
      grad_row(xr, yr, bmu, bxx, bxy, grad, l1_scale, n, dr);
    }
  });
}

void check_inputs(const at::Tensor& pred, const at::Tensor& target) {
  TORCH_CHECK(pred.dim() == 4, "photometric loss: expected [B, H, W, C] images, got ", pred.sizes());
  TORCH_CHECK(pred.sizes() == target.sizes(), "photometric loss: pred ", pred.sizes(), " and target ",
              target.sizes(), " differ in shape");
  TORCH_CHECK(pred.scalar_type() == target.scalar_type(), "photometric loss: pred and target differ in dtype");
  TORCH_CHECK(pred.device().is_cpu() && target.device().is_cpu(), "photometric loss: CPU tensors only");
  TORCH_CHECK(pred.numel() > 0, "photometric loss: empty image");
}

// -> (loss [] , maps [3, B, H, W, C] for backward, empty unless need_grad)
std::tuple<at::Tensor, at::Tensor> photometric_forward(at::Tensor pred, at::Tensor target, double lambda_dssim,
                                                       bool need_grad) {
  check_inputs(pred, target);
  pred = pred.contiguous();
  target = target.contiguous();
  const int64_t B = pred.size(0), H = pred.size(1), W = pred.size(2), C = pred.size(3);
  const int64_t N = pred.numel();
  auto maps = need_grad ? at::empty({3, B, H, W, C}, pred.options()) : at::empty({0}, pred.options());
  std::vector<double> row_abs(size_t(B * H)), row_ssim(size_t(B * H));
  AT_DISPATCH_FLOATING_TYPES(pred.scalar_type(), "photometric_forward", [&] {
    forward_impl<scalar_t>(pred.data_ptr<scalar_t>(), target.data_ptr<scalar_t>(), B, int(H), int(W), int(C),
                           scalar_t(lambda_dssim), need_grad, need_grad ? maps.data_ptr<scalar_t>() : nullptr,
                           row_abs.data(), row_ssim.data());
  });
  double sum_abs = 0.0, sum_ssim = 0.0;
  for (size_t r = 0; r < row_abs.size(); ++r) {
    sum_abs += row_abs[r];
    sum_ssim += row_ssim[r];
  }
  const double loss = (1.0 - lambda_dssim) * (sum_abs / double(N)) + lambda_dssim * (1.0 - sum_ssim / double(N));
  return {at::scalar_tensor(loss, pred.options()), maps};
}

// -> d loss / d pred, [B, H, W, C]
at::Tensor photometric_backward(at::Tensor grad_out, at::Tensor pred, at::Tensor target, at::Tensor maps,
                                double lambda_dssim) {
  check_inputs(pred, target);
  pred = pred.contiguous();
  target = target.contiguous();
  maps = maps.contiguous();
  const int64_t B = pred.size(0), H = pred.size(1), W = pred.size(2), C = pred.size(3);
  TORCH_CHECK(maps.numel() == 3 * pred.numel() && maps.scalar_type() == pred.scalar_type(),
              "photometric_backward: maps from a forward without need_grad");
  const double grad = grad_out.item<double>();
  auto dx = at::empty_like(pred);
  AT_DISPATCH_FLOATING_TYPES(pred.scalar_type(), "photometric_backward", [&] {
    backward_impl<scalar_t>(pred.data_ptr<scalar_t>(), target.data_ptr<scalar_t>(), maps.data_ptr<scalar_t>(), B,
                            int(H), int(W), int(C), scalar_t(lambda_dssim), scalar_t(grad), dx.data_ptr<scalar_t>());
  });
  return dx;
}

// The semantic field's loss (semantic/field.py `field_loss`), fused: per pixel p with rendered
// latent x_p [k], CRR label y_p (-1 none) and target t_p [k] where valid_p,
//   ce = mean over the pixels with y_p >= 0 of -log softmax(normalize(x_p) . normalize(T)^T / tau)[y_p]
//   l2 = mean over the valid pixels of |x_p - t_p|^2
// (normalize(v) = v / max(|v|, 1e-12), as F.normalize), and, when asked, d ce / d x and
// d l2 / d x per pixel. Sums are accumulated in double per fixed 1024-pixel chunk and the chunks
// added in order: the same result on any number of threads.
constexpr int64_t FIELD_CHUNK = 1024;

template <typename T>
void field_impl(const T* x, const int64_t* labels, const T* target, const bool* valid, const T* text, int64_t P,
                int k, int C, double tau, bool grad, T* d_ce, T* d_l2, double& ce_out, double& l2_out) {
  const T eps = T(1e-12);
  std::vector<T> tn(size_t(C) * k);
  for (int c = 0; c < C; ++c) {
    T ss = 0;
    for (int j = 0; j < k; ++j) ss += text[c * k + j] * text[c * k + j];
    const T n = std::max(std::sqrt(ss), eps);
    for (int j = 0; j < k; ++j) tn[c * k + j] = text[c * k + j] / n;
  }
  int64_t n_keep = 0, n_valid = 0;
  for (int64_t p = 0; p < P; ++p) {
    TORCH_CHECK(labels[p] < C, "field_forward: label ", labels[p], " at pixel ", p, " is not below the ", C,
                " classes");
    n_keep += labels[p] >= 0;
    n_valid += valid[p];
  }
  const T inv_keep = n_keep ? T(1) / T(n_keep) : T(0), inv_valid = n_valid ? T(1) / T(n_valid) : T(0);
  const T inv_tau = T(1.0 / tau);
  const int64_t n_chunks = (P + FIELD_CHUNK - 1) / FIELD_CHUNK;
  std::vector<double> ce_part(size_t(std::max<int64_t>(n_chunks, 1)), 0.0), l2_part(ce_part.size(), 0.0);
  std::atomic<int64_t> next{0};
  const int nt = int(std::min<int64_t>(std::max(1, at::get_num_threads()), std::max<int64_t>(1, P / 8192)));
  run_threads(nt, [&](int) {
    std::vector<T> xh(k), gxh(k), logit(C);
    for (int64_t ch; (ch = next.fetch_add(1)) < n_chunks;) {
      double ce_s = 0, l2_s = 0;
      for (int64_t p = ch * FIELD_CHUNK, pe = std::min(P, p + FIELD_CHUNK); p < pe; ++p) {
        const T* xp = x + p * k;
        if (valid[p]) {
          const T* tp = target + p * k;
          double s = 0;
          for (int j = 0; j < k; ++j) {
            const T diff = xp[j] - tp[j];
            s += double(diff) * double(diff);
            if (grad) d_l2[p * k + j] = T(2) * diff * inv_valid;
          }
          l2_s += s;
        } else if (grad) {
          for (int j = 0; j < k; ++j) d_l2[p * k + j] = T(0);
        }
        const int64_t y = labels[p];
        if (y < 0) {
          if (grad)
            for (int j = 0; j < k; ++j) d_ce[p * k + j] = T(0);
          continue;
        }
        T ss = 0;
        for (int j = 0; j < k; ++j) ss += xp[j] * xp[j];
        const T norm = std::sqrt(ss), n = std::max(norm, eps), inv_n = T(1) / n;
        for (int j = 0; j < k; ++j) xh[j] = xp[j] * inv_n;
        T m = -std::numeric_limits<T>::infinity();
        for (int c = 0; c < C; ++c) {
          T l = 0;
          for (int j = 0; j < k; ++j) l += xh[j] * tn[c * k + j];
          logit[c] = l * inv_tau;
          m = std::max(m, logit[c]);
        }
        const T ly = logit[y];
        T sum = 0;
        for (int c = 0; c < C; ++c) {
          logit[c] = std::exp(logit[c] - m);  // now the unnormalised softmax
          sum += logit[c];
        }
        ce_s += double(m - ly) + std::log(double(sum));  // log-sum-exp minus the label's logit
        if (!grad) continue;
        for (int j = 0; j < k; ++j) gxh[j] = 0;
        const T inv_sum = T(1) / sum, scale = inv_keep * inv_tau;
        for (int c = 0; c < C; ++c) {
          const T dl = (logit[c] * inv_sum - T(c == y)) * scale;
          for (int j = 0; j < k; ++j) gxh[j] += dl * tn[c * k + j];
        }
        if (norm > eps) {  // through x / |x|; below eps the norm is the constant eps
          T dot = 0;
          for (int j = 0; j < k; ++j) dot += xh[j] * gxh[j];
          for (int j = 0; j < k; ++j) d_ce[p * k + j] = (gxh[j] - xh[j] * dot) * inv_n;
        } else {
          for (int j = 0; j < k; ++j) d_ce[p * k + j] = gxh[j] * inv_n;
        }
      }
      ce_part[ch] = ce_s;
      l2_part[ch] = l2_s;
    }
  });
  double ce = 0, l2 = 0;
  for (int64_t c = 0; c < n_chunks; ++c) {
    ce += ce_part[c];
    l2 += l2_part[c];
  }
  ce_out = n_keep ? ce / double(n_keep) : 0.0;
  l2_out = n_valid ? l2 / double(n_valid) : 0.0;
}

// rendered [P, k], labels [P] int64 (-1 none), target [P, k], valid [P] bool, text [C, k] ->
// (losses [2] = (ce, l2), d ce / d rendered [P, k], d l2 / d rendered [P, k]; empty when !need_grad)
std::tuple<at::Tensor, at::Tensor, at::Tensor> field_forward(at::Tensor rendered, at::Tensor labels, at::Tensor target,
                                                             at::Tensor valid, at::Tensor text, double temperature,
                                                             bool need_grad) {
  for (auto* t : {&rendered, &labels, &target, &valid, &text})
    TORCH_CHECK(!t->is_cuda() && t->is_contiguous(), "field_forward: inputs must be contiguous CPU tensors");
  TORCH_CHECK(rendered.dim() == 2 && target.sizes() == rendered.sizes() && text.dim() == 2 &&
                  text.size(1) == rendered.size(1) && labels.dim() == 1 && labels.size(0) == rendered.size(0) &&
                  valid.sizes() == labels.sizes(),
              "field_forward: expected rendered/target [P, k], labels/valid [P], text [C, k]");
  TORCH_CHECK(labels.scalar_type() == at::kLong && valid.scalar_type() == at::kBool &&
                  target.scalar_type() == rendered.scalar_type() && text.scalar_type() == rendered.scalar_type(),
              "field_forward: labels int64, valid bool, target and text of rendered's dtype");
  TORCH_CHECK(temperature > 0, "field_forward: temperature must be positive");
  const int64_t P = rendered.size(0);
  const int k = int(rendered.size(1)), C = int(text.size(0));
  auto opts = rendered.options();
  auto d_ce = need_grad ? at::empty({P, k}, opts) : at::empty({0}, opts);
  auto d_l2 = need_grad ? at::empty({P, k}, opts) : at::empty({0}, opts);
  double ce = 0, l2 = 0;
  AT_DISPATCH_FLOATING_TYPES(rendered.scalar_type(), "field_forward", [&] {
    field_impl<scalar_t>(rendered.data_ptr<scalar_t>(), labels.data_ptr<int64_t>(), target.data_ptr<scalar_t>(),
                         valid.data_ptr<bool>(), text.data_ptr<scalar_t>(), P, k, C, temperature, need_grad,
                         need_grad ? d_ce.data_ptr<scalar_t>() : nullptr,
                         need_grad ? d_l2.data_ptr<scalar_t>() : nullptr, ce, l2);
  });
  auto losses = at::empty({2}, opts);
  losses[0] = ce;
  losses[1] = l2;
  return {losses, d_ce, d_l2};
}

}  // namespace

TORCH_LIBRARY(econsg_losses, m) {
  m.def("photometric_forward", &photometric_forward);
  m.def("photometric_backward", &photometric_backward);
  m.def("field_forward", &field_forward);
}
