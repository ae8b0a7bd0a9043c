// Tile rasteriser for 3D Gaussian splatting on the CPU: forward and exact backward.
//
// Inputs are the projected Gaussians (raster/project.py). Per 16x16 tile a list of Gaussian ids in
// depth order is built once in forward and reused by backward. Tiles run in parallel
// (torch.get_num_threads() threads, each taking the next tile). Rules as 3DGS:
// alpha = min(0.99, o * exp(power)), alpha below 1/255 skipped, a pixel stops before the
// Gaussian that would take T below 1e-4. The backward walks
// each pixel's list back to front, recovering T by division, as the 3DGS CUDA backward does.
//
// Within a tile only rows inside the box where o * exp(power) >= 1/255 is possible are visited;
// the box is the bounding box of that ellipse plus one pixel, so this changes no result. A row
// whose powers all lie below that ellipse's bound (less a margin) is skipped before the exp, and
// a Gaussian narrower than 8 columns in a tile runs on an 8-lane window of the rows: neither
// changes a bit of the results (every lane runs the same expressions; the lane sums keep their order).

// Registered as torch.ops.econsg_raster.{forward,backward} rather than a pybind11 module:
// torch/extension.h alone costs three times the compile time of the rest of the file.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "simd.h"
#include "threads.h"
#include <atomic>
#include <barrier>
#include <memory>
#include <optional>
#include <thread>

#include <algorithm>
#include <chrono>
#include <ctime>
#include <cmath>
#include <cstring>
#if defined(__AVX2__) || defined(__AVX512F__)
#include <immintrin.h>
#endif
#include <limits>
#include <type_traits>
#include <vector>

namespace {

int num_threads_() { return std::max(1, at::get_num_threads()); }

using econsg::run_threads;  // threads.h: plain threads, not OpenMP

// Work counters for the roofline benchmark (bench/roofline.py): tile rows inside a Gaussian's box
// (the nominal work: 16 lanes each, whichever window runs them), the pixel lanes forward and
// backward actually evaluate (a 16- or 8-lane window per row), and the calls. Each thread counts locally and adds once a call.
std::atomic<int64_t> g_rows_fwd{0}, g_rows_bwd{0}, g_lanes_fwd{0}, g_lanes_bwd{0}, g_calls_fwd{0}, g_calls_bwd{0};

}  // namespace

namespace {

constexpr int TILE = 16;
constexpr int TILE_PIX = TILE * TILE;

// One tile row of 16 pixels is one GCC vector (AVX-512 register for float where available, split
// into narrower registers elsewhere); every pixel of a row is composited independently, so the
// row update is branch-free vector code. A (tile, Gaussian) entry whose pixel box spans fewer than
// 8 of the tile's columns runs on an 8-lane window of the row instead (half the vector work: on
// AMD's double-pumped AVX-512 a 256-bit op costs half a 512-bit one): the lanes outside the box
// never draw, and every lane is computed by the same expressions, so the results are the same bit
// for bit (the backward's lane sums are arranged to add in the 16-lane order, see sum_window).
// The double instantiation (tests, gradcheck) is the same code with std::exp per lane.
template <typename T, int NL>
struct LanesN;
template <>
struct LanesN<float, 16> {
  typedef float V __attribute__((vector_size(16 * sizeof(float))));
  typedef int32_t L;
  typedef int32_t I __attribute__((vector_size(16 * sizeof(int32_t))));
};
template <>
struct LanesN<float, 8> {
  typedef float V __attribute__((vector_size(8 * sizeof(float))));
  typedef int32_t L;
  typedef int32_t I __attribute__((vector_size(8 * sizeof(int32_t))));
};
template <>
struct LanesN<double, 16> {
  typedef double V __attribute__((vector_size(16 * sizeof(double))));
  typedef int64_t L;
  typedef int64_t I __attribute__((vector_size(16 * sizeof(int64_t))));
};
template <>
struct LanesN<double, 8> {
  typedef double V __attribute__((vector_size(8 * sizeof(double))));
  typedef int64_t L;
  typedef int64_t I __attribute__((vector_size(8 * sizeof(int64_t))));
};
template <typename T>
using Lanes = LanesN<T, 16>;

// unaligned vector load / store from the tile state arrays
template <typename V, typename P>
inline V load_v(const P* p) {
  V v;
  std::memcpy(&v, p, sizeof(V));
  return v;
}
template <typename V, typename P>
inline void store_v(P* p, const V& v) {
  std::memcpy(p, &v, sizeof(V));
}

// exp for power <= 0 (Cody-Waite range reduction and the Cephes expf polynomial, about 1 ulp).
// Forward and backward both use it, so the recovered transmittances match the forward pass.
template <typename T, int NL>
inline typename LanesN<T, NL>::V exp_nonpos(typename LanesN<T, NL>::V x) {
  typedef typename LanesN<T, NL>::V V;
  typedef typename LanesN<T, NL>::I I;
  if constexpr (std::is_same<T, double>::value) {
    for (int i = 0; i < NL; ++i) x[i] = std::exp(x[i]);
    return x;
  } else {
    const V lo = V{} - 87.0f;
    x = x < lo ? lo : x;
    const V n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;  // round to nearest
    V r = x - n * 0.693359375f;
    r = r + n * 2.12194440e-4f;
    V p = V{} + 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    const V y = p * r * r + r + 1.0f;
    const I bits = (__builtin_convertvector(n, I) + 127) << 23;
    return y * reinterpret_cast<const V&>(bits);
  }
}

// float lanes: one mask test (AVX-512) or two (AVX2) instead of the shuffle tree below, which
// the forward pays twice per tile row (measured: bench/roofline.py, raster_fwd_gflops_per_core)
#if defined(__AVX512F__)
inline bool any_lane(Lanes<float>::I m) {
  __m512i v;
  std::memcpy(&v, &m, sizeof(v));
  return _mm512_test_epi32_mask(v, v) != 0;
}
#elif defined(__AVX2__)
inline bool any_lane(Lanes<float>::I m) {
  __m256i lo, hi;
  std::memcpy(&lo, &m, sizeof(lo));
  std::memcpy(&hi, reinterpret_cast<const char*>(&m) + sizeof(lo), sizeof(hi));
  const __m256i v = _mm256_or_si256(lo, hi);
  return !_mm256_testz_si256(v, v);
}
#endif

#if defined(__AVX2__) || defined(__AVX512F__)
inline bool any_lane(LanesN<float, 8>::I m) {
  __m256i v;
  std::memcpy(&v, &m, sizeof(v));
  return !_mm256_testz_si256(v, v);
}
#endif
inline bool any_lane(LanesN<double, 8>::I m) {
  bool any = false;
  for (int i = 0; i < 8; ++i) any |= m[i] != 0;
  return any;
}

template <typename I>
inline bool any_lane(I m) {
  // pairwise halving, as in sum_lanes, instead of 15 lane extractions
  m |= __builtin_shuffle(m, I{8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7});
  m |= __builtin_shuffle(m, I{4, 5, 6, 7, 0, 1, 2, 3, 12, 13, 14, 15, 8, 9, 10, 11});
  m |= __builtin_shuffle(m, I{2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9, 14, 15, 12, 13});
  m |= __builtin_shuffle(m, I{1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, 13, 12, 15, 14});
  return m[0] != 0;
}

template <typename T, typename V, typename I>
inline T sum_lanes(V v) {
  // pairwise halving: 4 vector adds instead of 15 dependent scalar ones
  v += __builtin_shuffle(v, I{8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7});
  v += __builtin_shuffle(v, I{4, 5, 6, 7, 0, 1, 2, 3, 12, 13, 14, 15, 8, 9, 10, 11});
  v += __builtin_shuffle(v, I{2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9, 14, 15, 12, 13});
  v += __builtin_shuffle(v, I{1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, 13, 12, 15, 14});
  return v[0];
}

// The sum of an NL-lane window starting at lane s of a 16-lane row, in the order sum_lanes adds
// the row with zeros outside the window: its first halving step pairs lane i with i + 8, exactly
// one of which lies in an 8-lane window, so that step is a rotation of the window by s; the
// remaining steps are the 8-lane tree. (Zero signs may differ; the per-Gaussian sums, which
// start from +0, do not.)
template <typename T, int NL>
inline T sum_window(typename LanesN<T, NL>::V v, int s) {
  typedef typename LanesN<T, NL>::V V;
  typedef typename LanesN<T, NL>::I I;
  if constexpr (NL == 16) {
    return sum_lanes<T, V, I>(v);
  } else {
    static_assert(NL == 8, "8 or 16 lanes");
    I rot;
    for (int i = 0; i < 8; ++i) rot[i] = (i - s) & 7;
    v = __builtin_shuffle(v, rot);
    v += __builtin_shuffle(v, I{4, 5, 6, 7, 0, 1, 2, 3});
    v += __builtin_shuffle(v, I{2, 3, 0, 1, 6, 7, 4, 5});
    v += __builtin_shuffle(v, I{1, 0, 3, 2, 5, 4, 7, 6});
    return v[0];
  }
}

// Per Gaussian, the pixel box outside which o * exp(power) < 1/255 for sure: the bounding box
// of that ellipse plus one pixel. Pixels outside it would be skipped by the 1/255 rule anyway.
// Column 4 holds (as float bits) a power below which the same is sure: log(1 / (255 o)) less a
// margin far above exp_nonpos's error. The kernels test a row's powers against it before the
// exp and skip the row when no lane reaches it; the exact alpha test decides as before, so this
// changes no result either (it only answers the common "nothing here" early).
constexpr int BOX = 5;
inline float box_power_min(const int32_t* b) {
  float v;
  std::memcpy(&v, b + 4, sizeof(v));
  return v;
}
// The cache lines of a list entry's Gaussian (reach box, mean, conic, opacity, features), asked
// for PREFETCH_AHEAD entries before the kernels read them. A tile's list runs in depth order, so
// each entry's data lies at a random place; without this the first load of the box missed the
// cache on most entries (perf: ~9 % of the backward's samples on that one load). No arithmetic
// changes. always_inline: GCC takes a function made only of prefetches for one without effects
// and deletes its calls (a plain inline helper left no prefetch in the object code).
constexpr int PREFETCH_AHEAD = 4;
template <typename T>
__attribute__((always_inline)) inline void prefetch_entry(int32_t g, const int32_t* boxes, const T* means2d, const T* conics, const T* opac,
                           const T* feat, int D) {
  __builtin_prefetch(boxes + BOX * g);
  __builtin_prefetch(means2d + 2 * g);
  __builtin_prefetch(conics + 3 * g);
  __builtin_prefetch(opac + g);
  const T* f = feat + int64_t(g) * D;
  __builtin_prefetch(f);
  __builtin_prefetch(f + D - 1);
}

template <typename T>
void reach_boxes(const T* conics, const T* means2d, const T* opac, const int64_t* order, int64_t M,
                 int32_t* boxes /* [N, BOX] x0, x1, y0, y1, power bound */, int64_t g_lo = 0,
                 int64_t g_hi = std::numeric_limits<int64_t>::max()) {
  for (int64_t k = 0; k < M; ++k) {
    const int64_t g = order[k];
    if (g < g_lo || g >= g_hi) continue;  // another thread's rows (see build_lists)
    int32_t* b = boxes + BOX * g;
    const double thr = std::log(255.0 * double(opac[g]));
    const float pmin = -std::numeric_limits<float>::infinity();
    std::memcpy(b + 4, &pmin, sizeof(pmin));
    const double ca = conics[3 * g], cb = conics[3 * g + 1], cc = conics[3 * g + 2];
    const double det = ca * cc - cb * cb;
    if (!(thr >= 0)) {  // opacity below 1/255: never drawn, an empty box
      b[0] = 1 << 30; b[1] = -(1 << 30); b[2] = 1 << 30; b[3] = -(1 << 30);
      continue;
    }
    const double hx = std::sqrt(2.0 * thr * cc / det) + 1.0;
    const double hy = std::sqrt(2.0 * thr * ca / det) + 1.0;
    if (!(det > 0) || !(hx < 1e7) || !(hy < 1e7)) {
      b[0] = -(1 << 30); b[1] = 1 << 30; b[2] = -(1 << 30); b[3] = 1 << 30;
      continue;
    }
    const double mx = means2d[2 * g], my = means2d[2 * g + 1];
    auto to_int = [](double v) { return int32_t(std::min(1e9, std::max(-1e9, v))); };
    b[0] = to_int(std::ceil(mx - hx));
    b[1] = to_int(std::floor(mx + hx));
    b[2] = to_int(std::ceil(my - hy));
    b[3] = to_int(std::floor(my + hy));
    const float bound = float(-thr - 1e-3);  // alpha >= 1/255 needs power >= -thr
    std::memcpy(b + 4, &bound, sizeof(bound));
  }
}

// The tiles of a Gaussian's list entries: those of its projected rect (`rect`, from its radius)
// that its reach box (`b`) touches and where its ellipse of the power bound reaches some point of
// the tile. A tile left out would have every pixel skipped by the kernels anyway (the forward's
// box test or its row pre-test, the backward's zero slot, which adds +0 to a sum that starts at
// +0), so leaving it out changes no result.
inline void entry_tiles(const int32_t* r, const int32_t* b, int& tx0, int& tx1, int& ty0, int& ty1) {
  auto tile_of = [](int32_t v) { return v >= 0 ? v / TILE : -((-v + TILE - 1) / TILE); };  // floor(v / TILE)
  tx0 = std::max(r[0], tile_of(b[0]));
  tx1 = std::min(r[1], tile_of(b[1]));
  ty0 = std::max(r[2], tile_of(b[2]));
  ty1 = std::min(r[3], tile_of(b[3]));
}

// Whether the Gaussian's power -0.5 (a dx^2 + c dy^2) - b dx dy can reach its bound `pmin` (the
// reach box's column 4) anywhere on the square of tile (tx, ty)'s pixel centres: the largest power
// there, in double, from the corner-clamped minimum of the positive definite quadratic along each
// edge (the square holds the mean, or its minimum lies on an edge). The kernels' powers round in
// float, far less than the extra 1e-3 of margin; a conic that is not positive definite, or an
// infinite bound, keeps every tile. Only a box two tiles wide and high is tested: in a box one tile
// wide (or high) the ellipse spans the box's rows (columns) less the box's one-pixel margin, so
// every tile of it but a margin's holds some.
struct TileTest {
  double mx, my, ca, cb, cc, lim;
  bool all;  // every tile of the box
};
template <typename T>
inline TileTest tile_test(const T* means2d, const T* conics, const int32_t* b, int64_t g, bool wide) {
  TileTest e;
  e.ca = conics[3 * g], e.cb = conics[3 * g + 1], e.cc = conics[3 * g + 2];
  e.mx = means2d[2 * g], e.my = means2d[2 * g + 1];
  const double pmin = double(box_power_min(b));
  e.lim = -2.0 * (pmin - 1e-3);  // q <= lim: the power reaches pmin less the margin
  e.all = !wide || !(pmin > -std::numeric_limits<double>::infinity()) || !(e.ca > 0) || !(e.cc > 0) ||
          !(e.ca * e.cc - e.cb * e.cb > 0);
  return e;
}
inline bool tile_reached(const TileTest& e, int tx, int ty) {
  if (e.all) return true;
  const double x0 = double(tx * TILE) - e.mx, x1 = x0 + (TILE - 1);
  const double y0 = double(ty * TILE) - e.my, y1 = y0 + (TILE - 1);
  if (x0 <= 0 && x1 >= 0 && y0 <= 0 && y1 >= 0) return true;
  auto q = [&](double x, double y) { return e.ca * x * x + 2.0 * e.cb * x * y + e.cc * y * y; };
  double best = std::numeric_limits<double>::infinity();
  for (double x : {x0, x1}) best = std::min(best, q(x, std::clamp(-e.cb * x / e.cc, y0, y1)));
  for (double y : {y0, y1}) best = std::min(best, q(std::clamp(-e.cb * y / e.ca, x0, x1), y));
  return best <= e.lim;
}

// Per-tile lists: Gaussians visited in depth order, so every list comes out sorted. On nt threads,
// each first computing the reach boxes of its range of Gaussian indices, then counting and filling
// the tile entries of its own contiguous part of `order`: a tile's list is part 0's entries, then
// part 1's, ..., the same list as one thread builds. One parallel region: boxes, counts, prefix
// sums and the allocation of the lists (thread 0, the caller), fill.
constexpr int LIST_PREFETCH = 8;  // Gaussians ahead in the count pass
template <typename T>
void build_lists(const int32_t* rect, const int64_t* order, int64_t M, int n_tx, int n_ty, const T* conics,
                 const T* means2d, const T* opac, int64_t N, int32_t* boxes, int64_t* offsets /* [n_tiles + 1] */,
                 at::Tensor& ids_t) {
  const int n_tiles = n_tx * n_ty;
  const int nt = int(std::max<int64_t>(1, std::min<int64_t>(num_threads_(), M / 4096)));
  std::vector<int64_t> cursor(size_t(nt) * n_tiles, 0);  // [part][tile]: count, then fill position
  auto part = [&](int t, int64_t& lo, int64_t& hi) {
    lo = M * t / nt;
    hi = M * (t + 1) / nt;
  };
  int32_t* ids = nullptr;
  std::barrier sync(nt);
  run_threads(nt, [&](int t) {
    int64_t lo, hi;
    part(t, lo, hi);
    // boxes by Gaussian index range, not by depth-order part: rows written in random order by
    // both threads would share cache lines (20-byte rows), and that ping-pong cost 1-4 CPU-ms
    // a call when both threads ran at once
    reach_boxes(conics, means2d, opac, order, M, boxes, N * t / nt, N * (t + 1) / nt);
    sync.arrive_and_wait();  // every box written: the entries' tiles read them
    // each entry's (tile, Gaussian) once, in order: the fill replays these, so it writes exactly the
    // entries counted (no second pass over the boxes and no second decision to agree with the first)
    int64_t* cnt = cursor.data() + size_t(t) * n_tiles;
    std::vector<std::pair<int32_t, int32_t>> mine;
    mine.reserve(size_t(3 * (hi - lo)));
    int tx0, tx1, ty0, ty1;
    for (int64_t k = lo; k < hi; ++k) {
      if (k + LIST_PREFETCH < hi) {  // depth order visits the Gaussians' rows at random places
        const int64_t gn = order[k + LIST_PREFETCH];
        __builtin_prefetch(rect + 4 * gn);
        __builtin_prefetch(boxes + BOX * gn);
        __builtin_prefetch(means2d + 2 * gn);
        __builtin_prefetch(conics + 3 * gn);
      }
      const int64_t g = order[k];
      const int32_t* b = boxes + BOX * g;
      entry_tiles(rect + 4 * g, b, tx0, tx1, ty0, ty1);
      const TileTest e = tile_test(means2d, conics, b, g, tx1 > tx0 && ty1 > ty0);
      for (int ty = ty0; ty <= ty1; ++ty)
        for (int tx = tx0; tx <= tx1; ++tx)
          if (tile_reached(e, tx, ty)) {
            cnt[ty * n_tx + tx]++;
            mine.emplace_back(ty * n_tx + tx, int32_t(g));
          }
    }
    sync.arrive_and_wait();
    if (t == 0) {  // counts -> each part's first position in each tile's list; the lists' storage
      offsets[0] = 0;
      for (int tile = 0; tile < n_tiles; ++tile) {
        int64_t pos = offsets[tile];
        for (int u = 0; u < nt; ++u) {
          const int64_t c = cursor[size_t(u) * n_tiles + tile];
          cursor[size_t(u) * n_tiles + tile] = pos;
          pos += c;
        }
        offsets[tile + 1] = pos;
      }
      ids_t = at::empty({offsets[n_tiles]}, at::kInt);
      ids = ids_t.data_ptr<int32_t>();
    }
    sync.arrive_and_wait();
    int64_t* fill = cnt;
    for (const auto& [tile, g] : mine) ids[fill[tile]++] = g;
  });
}

// Tiles in the order the threads take them: row-major (neighbouring tiles share Gaussians, so
// this order keeps their data in cache: longest-list-first measured 7 % slower on one thread),
// except that the 4 x threads tiles with the shortest lists go last, so no thread is left working
// alone on a long tile at the end. Which thread renders a tile does not change any result.
inline std::vector<int> tile_schedule(const int64_t* offsets, int n_tiles, int nt) {
  std::vector<int> order(n_tiles);
  for (int t = 0; t < n_tiles; ++t) order[t] = t;
  const int tail = std::min(n_tiles, 4 * nt);
  if (nt <= 1 || tail == n_tiles) return order;
  auto len = [&](int t) { return offsets[t + 1] - offsets[t]; };
  std::vector<int> by_len(order);
  std::stable_sort(by_len.begin(), by_len.end(), [&](int a, int b) { return len(a) < len(b); });
  std::vector<char> last(n_tiles, 0);
  for (int i = 0; i < tail; ++i) last[by_len[i]] = 1;
  std::stable_partition(order.begin(), order.end(), [&](int t) { return !last[t]; });
  return order;
}

// Calls fn(std::integral_constant<int, DC>) with DC = D for the channel counts training renders
// (3 colours + depth; the 6-channel latent field; the benchmark's 9 + depth), else DC = 0 (the
// count at run time). The kernels' channel loops are unrolled for the constant counts. The
// kernels dispatch once a call, around their threads (per entry it cost the forward ~5 %).
template <typename F>
inline void with_channels(int D, F&& fn) {
  switch (D) {
    case 4: fn(std::integral_constant<int, 4>{}); break;
    case 6: fn(std::integral_constant<int, 6>{}); break;
    case 10: fn(std::integral_constant<int, 10>{}); break;
    default: fn(std::integral_constant<int, 0>{});
  }
}

// A thread's record of the blending weights one walk over a view's lists computes (`forward_record`,
// `backward_record`): per drawn (pixel, list entry) pair the pixel's place in its tile (row * 16 +
// column) and the weight, entry by entry as the walk meets them.
template <typename T>
struct Rec {
  std::unique_ptr<uint8_t[]> pix;  // the first n hold pairs (the rest, up to cap, is room to write into)
  std::unique_ptr<T[]> w;
  size_t n = 0, cap = 0;
  void grow(size_t need) {  // to at least `need`, without zeroing the room
    const size_t room = std::max<size_t>({2 * cap, need, size_t(1) << 16});
    std::unique_ptr<uint8_t[]> p(new uint8_t[room]);
    std::unique_ptr<T[]> q(new T[room]);
    if (n) {
      std::memcpy(p.get(), pix.get(), n);
      std::memcpy(q.get(), w.get(), n * sizeof(T));
    }
    pix = std::move(p);
    w = std::move(q);
    cap = room;
  }
  // every lane written, the end advanced past the drawn ones: no branch a lane
  template <int NL, typename I, typename V>
  __attribute__((always_inline)) inline void add(int at, const I& ok, const V& wv) {
    if (n + NL > cap) [[unlikely]]
      grow(n + NL);
    uint8_t* const p = pix.get() + n;
    T* const q = w.get() + n;
    size_t k = 0;
    for (int i = 0; i < NL; ++i) {
      p[k] = uint8_t(at + i);
      q[k] = wv[i];
      k += ok[i] != 0;
    }
    n += k;
  }
};

// Where each list entry's pairs lie in the threads' records (filled by the recording walks).
struct RecIndex {
  int64_t* start;
  int64_t* count;
  int32_t* thread;
};

template <typename T>
struct FwdTile {
  T* trans;
  typename Lanes<T>::L* last;
  typename Lanes<T>::L* done;
  T* acc;
  int D;
  Rec<T>* rec = nullptr;
};

// One list entry (Gaussian g at position pos1 - 1 of the tile's list) over rows ry0..ry1 of the
// NL-lane window starting at tile column s; DC > 0: the channel count D as a constant (the
// channel loop unrolled), else st.D.
//
// Rows run in fours, then pairs: the rows' powers are pre-tested together (one branch for four
// rows: measured 9 % faster than pairs, which were 11 % faster than single rows), and each row's
// step then runs without a branch on whether a lane draws. A row in which no lane
// draws writes back what it read: its weights are +0, and acc + (+-0) * f is acc, because acc
// starts at +0 and a sum of them never becomes -0. Every lane runs the expressions it ran one row
// at a time, so the results are the same bit for bit.
template <typename T, int NL, int DC = 0, bool REC = false>
inline void fwd_entry(const FwdTile<T>& st, int s, int ry0, int ry1, int x0, int y0, T mx, T my, T ca, T cb,
                      T cc, T o, T pmin, const T* f, typename Lanes<T>::L pos1, int& alive) {
  typedef typename LanesN<T, NL>::V V;
  typedef typename LanesN<T, NL>::I I;
  const T alpha_min = T(1.0 / 255.0);
  const int D = DC > 0 ? DC : st.D;
  V px;
  for (int i = 0; i < NL; ++i) px[i] = T(i) + T(x0 + s);
  const V dx = mx - px;
  const V qx = ca * dx * dx;
  auto step = [&](int at, const V& power, const I& dn, const I& maybe) __attribute__((always_inline)) {
    V alpha = o * exp_nonpos<T, NL>(power < T(0) ? power : V{});
    alpha = alpha < T(0.99) ? alpha : V{} + T(0.99);
    const I hit = maybe & (power <= T(0)) & (alpha >= alpha_min);
    const V tr = load_v<V>(st.trans + at);
    const V next_t = tr * (T(1) - alpha);
    const I stop = hit & (next_t < T(1e-4));
    const I ok = hit & ~stop;
    if (any_lane(stop)) {
      store_v(st.done + at, dn | stop);
      for (int i = 0; i < NL; ++i) alive -= stop[i] != 0;
    }
    const V w = ok ? alpha * tr : V{};
    if constexpr (REC) st.rec->template add<NL>(at, ok, w);
    store_v(st.trans + at, ok ? next_t : tr);
    store_v(st.last + at, ok ? I{} + pos1 : load_v<I>(st.last + at));
    T* a = st.acc + at;
    for (int d = 0; d < D; ++d) store_v(a + d * TILE_PIX, load_v<V>(a + d * TILE_PIX) + w * f[d]);
  };
  auto power_at = [&](int r) __attribute__((always_inline)) {
    const T dy = my - T(y0 + r);
    return V(T(-0.5) * (qx + cc * dy * dy) - cb * dx * dy);
  };
  int r = ry0;
  for (; r + 3 <= ry1; r += 4) {
    const int at0 = r * TILE + s, at1 = at0 + TILE, at2 = at1 + TILE, at3 = at2 + TILE;
    const V power0 = power_at(r), power1 = power_at(r + 1), power2 = power_at(r + 2), power3 = power_at(r + 3);
    const I dn0 = load_v<I>(st.done + at0), dn1 = load_v<I>(st.done + at1);
    const I dn2 = load_v<I>(st.done + at2), dn3 = load_v<I>(st.done + at3);
    const I maybe0 = (dn0 == 0) & (power0 >= pmin), maybe1 = (dn1 == 0) & (power1 >= pmin);
    const I maybe2 = (dn2 == 0) & (power2 >= pmin), maybe3 = (dn3 == 0) & (power3 >= pmin);
    if (!any_lane((maybe0 | maybe1) | (maybe2 | maybe3))) continue;
    step(at0, power0, dn0, maybe0);
    step(at1, power1, dn1, maybe1);
    step(at2, power2, dn2, maybe2);
    step(at3, power3, dn3, maybe3);
  }
  for (; r < ry1; r += 2) {
    const int at0 = r * TILE + s, at1 = at0 + TILE;
    const V power0 = power_at(r), power1 = power_at(r + 1);
    const I dn0 = load_v<I>(st.done + at0), dn1 = load_v<I>(st.done + at1);
    const I maybe0 = (dn0 == 0) & (power0 >= pmin), maybe1 = (dn1 == 0) & (power1 >= pmin);
    if (!any_lane(maybe0 | maybe1)) continue;
    step(at0, power0, dn0, maybe0);
    step(at1, power1, dn1, maybe1);
  }
  if (r == ry1) {
    const int at = r * TILE + s;
    const V power = power_at(r);
    const I dn = load_v<I>(st.done + at);
    const I maybe = (dn == 0) & (power >= pmin);
    if (any_lane(maybe)) step(at, power, dn, maybe);
  }
}

// Without AVX-512 a 16-float GCC vector is wider than any register, and GCC (12) lowers its
// comparisons and selects lane by lane, in scalar code (measured on AVX2: the forward and backward
// about 4x slower than on an AVX-512 machine of the same FMA peak). There a whole-row float entry
// runs as two 8-lane windows, columns 0-7 then 8-15, each in one AVX2 register: every pixel is
// composited by the same expressions (pixels are independent), and the backward adds the two
// windows' per-lane sums as the 16-lane tree's first halving step does (lane i + lane i + 8), so
// the results are the same bit for bit.
#if defined(__AVX512F__)
constexpr bool SPLIT_ROWS = false;
#else
constexpr bool SPLIT_ROWS = true;
#endif
// The build's choice, switchable at run time (`set_row_windows`) so that a test can hold the two
// paths to the same bits on any machine.
std::atomic<bool> g_split_rows{SPLIT_ROWS};
template <typename T>
inline bool split_rows() {
  return std::is_same<T, float>::value && g_split_rows.load(std::memory_order_relaxed);
}

// The window an entry runs on: 8 lanes starting at column s when its box covers fewer than 8 of
// the tile's columns, else the whole row (s = 0). Returns the lane count.
inline int entry_window(const int32_t* b, int x0, int x1, int& s) {
  const int lo = std::max(b[0], x0) - x0, hi = std::min(b[1], x1) - x0;
  if (hi - lo < 8) {
    s = std::min(lo, 8);
    return 8;
  }
  s = 0;
  return 16;
}

// The compositing head of raster.render (raster/_ext.py `_CompositeTiles`), fused into the
// kernels: the last of the D channels is depth. The forward writes image (over the background),
// alpha and expected depth instead of the raw channels; the backward builds dL/dout and dL/dT_final
// from the head's output gradients while it loads a tile. The same expressions, in the same
// order, as the torch ops they replace (compiled without FMA contraction: torch rounds every
// product), so the results are the same bit for bit.
template <typename T>
struct Head {
  const T* background = nullptr;  // [D - 1] or null (forward)
  const T* g_image = nullptr;     // [H, W, D - 1] (backward; any of these four may be null)
  const T* g_alpha = nullptr;     // [H, W]
  const T* g_depth = nullptr;     // [H, W]
  const T* g_t_bg = nullptr;      // [H, W]: dL/dimage . background (torch's sum, passed in)
  const T* depth = nullptr;       // [H, W]: the forward's expected depth
  T* g_colors = nullptr;          // [N, D - 1] and [N]: the feature gradient, split
  T* g_depths = nullptr;
};

// Writes a finished forward tile: the raw channels, or through the head image / alpha / depth
// (then `out` is the image [H, W, D - 1]; `alpha`, `depth` [H, W]).
template <typename T, typename L>
__attribute__((noinline, optimize("fp-contract=off"))) void store_fwd_tile(
    const T* acc, const T* trans, const L* last, int D, int x0, int x1, int y0, int y1, int W,
    const Head<T>* head, T* out, T* t_final, int32_t* n_contrib, T* alpha, T* depth) {
  for (int py = y0; py <= y1; ++py)
    for (int px_ = x0; px_ <= x1; ++px_) {
      const int at = (py - y0) * TILE + px_ - x0;
      const int64_t q = int64_t(py) * W + px_;
      const T tf = trans[at];
      t_final[q] = tf;
      n_contrib[q] = int32_t(last[at]);
      if (!head) {
        for (int d = 0; d < D; ++d) out[q * D + d] = acc[size_t(d) * TILE_PIX + at];
        continue;
      }
      const int C = D - 1;
      if (head->background) {
        for (int d = 0; d < C; ++d) {
          const T shade = tf * head->background[d];  // image + t_final[..., None] * background
          out[q * C + d] = acc[size_t(d) * TILE_PIX + at] + shade;
        }
      } else {
        for (int d = 0; d < C; ++d) out[q * C + d] = acc[size_t(d) * TILE_PIX + at];
      }
      const T a = T(1) - tf;  // alpha = 1 - t_final
      alpha[q] = a;
      const T a_safe = a < T(1e-10) ? T(1e-10) : a;  // alpha.clamp(min=1e-10)
      depth[q] = acc[size_t(C) * TILE_PIX + at] / a_safe;
    }
}

// Loads a backward tile's per-pixel state; returns the largest contributor count. Without the
// head g_out [H, W, D] and g_t [H, W] are given; with it they are assembled here.
template <typename T, typename L>
__attribute__((noinline, optimize("fp-contract=off"))) int load_bwd_tile(
    const T* t_final, const int32_t* n_contrib, const T* g_out, const T* g_t, const Head<T>* head, int D, int x0,
    int x1, int y0, int y1, int W, T* trans, T* gt_tfin, L* last, T* gout) {
  int max_last = 0;
  for (int py = y0; py <= y1; ++py)
    for (int px_ = x0; px_ <= x1; ++px_) {
      const int at = (py - y0) * TILE + px_ - x0;
      const int64_t q = int64_t(py) * W + px_;
      const T tf = t_final[q];
      trans[at] = tf;
      last[at] = n_contrib[q];
      max_last = std::max(max_last, int(n_contrib[q]));
      if (!head) {
        gt_tfin[at] = g_t ? g_t[q] * tf : T(0);  // no g_t: the feature gradients alone
        for (int d = 0; d < D; ++d) gout[size_t(d) * TILE_PIX + at] = g_out[q * D + d];
        continue;
      }
      // as _CompositeTiles.backward composed it: g_t = 0; += g_image . bg; -= g_alpha;
      // += where(alpha >= 1e-10, g_num * depth, 0) with g_num = g_depth / alpha_safe
      const int C = D - 1;
      T gt = T(0);
      if (head->g_t_bg) gt = gt + head->g_t_bg[q];
      if (head->g_image)
        for (int d = 0; d < C; ++d) gout[size_t(d) * TILE_PIX + at] = head->g_image[q * C + d];
      if (head->g_alpha) gt = gt - head->g_alpha[q];
      if (head->g_depth) {
        const T a = T(1) - tf;
        const T a_safe = a < T(1e-10) ? T(1e-10) : a;
        const T g_num = head->g_depth[q] / a_safe;
        gout[size_t(C) * TILE_PIX + at] = g_num;
        const T term = a >= T(1e-10) ? g_num * head->depth[q] : T(0);
        gt = gt + term;
      }
      gt_tfin[at] = gt * tf;
    }
  return max_last;
}

// REC: also record every drawn pair's weight (`recs`, one per thread; `ri` says where each entry's
// pairs went), the same walk with the same expressions.
template <typename T, bool REC = false>
void forward_impl(const T* means2d, const T* conics, const T* opac, const T* feat, int D,
                  const int64_t* offsets, const int32_t* ids, const int32_t* boxes, int W, int H,
                  int n_tx, int n_ty, T* out, T* t_final, int32_t* n_contrib, const Head<T>* head = nullptr,
                  T* alpha = nullptr, T* depth = nullptr, Rec<T>* recs = nullptr, const RecIndex* ri = nullptr) {
  typedef typename Lanes<T>::V V;
  typedef typename Lanes<T>::I I;
  typedef typename Lanes<T>::L L;
  const int n_tiles = n_tx * n_ty;
  V iota;
  for (int i = 0; i < TILE; ++i) iota[i] = T(i);
  const std::vector<int> schedule = tile_schedule(offsets, n_tiles, num_threads_());
  std::atomic<int> next_tile{0};
  const bool split = split_rows<T>();
  with_channels(D, [&](auto dc) {  // the channel count as a constant once a call, not per entry
  constexpr int DC = decltype(dc)::value;
  run_threads(num_threads_(), [&](int thread) {
    int64_t lanes_done = 0, rows_done = 0;
    std::vector<V> acc(size_t(TILE) * D), trans(TILE);  // V-typed storage: aligned rows
    std::vector<I> last(TILE), done(TILE);
    const FwdTile<T> st{reinterpret_cast<T*>(trans.data()), reinterpret_cast<L*>(last.data()),
                        reinterpret_cast<L*>(done.data()), reinterpret_cast<T*>(acc.data()), D,
                        REC ? recs + thread : nullptr};
    for (int next; (next = next_tile.fetch_add(1)) < n_tiles;) {
      const int tile = schedule[next];
      const int tx = tile % n_tx, ty = tile / n_tx;
      const int x0 = tx * TILE, y0 = ty * TILE;
      const int x1 = std::min(W, x0 + TILE) - 1, y1 = std::min(H, y0 + TILE) - 1;
      std::fill(acc.begin(), acc.end(), V{});
      const I outside_cols = iota > T(x1 - x0);
      for (int r = 0; r < TILE; ++r) {
        trans[r] = V{} + T(1);
        last[r] = I{};
        done[r] = (y0 + r > y1) ? I{} - 1 : outside_cols;  // pixels outside the image never draw
      }
      int alive = (x1 - x0 + 1) * (y1 - y0 + 1);
      const int64_t beg = offsets[tile], end = offsets[tile + 1];
      for (int64_t k = beg; k < end && alive > 0; ++k) {
        if (k + PREFETCH_AHEAD < end) prefetch_entry(ids[k + PREFETCH_AHEAD], boxes, means2d, conics, opac, feat, D);
        const int32_t g = ids[k];
        const int32_t* b = boxes + BOX * g;
        if (b[1] < x0 || b[0] > x1) continue;
        const int ry0 = std::max(y0, b[2]) - y0, ry1 = std::min(y1, b[3]) - y0;
        const T mx = means2d[2 * g], my = means2d[2 * g + 1];
        const T ca = conics[3 * g], cb = conics[3 * g + 1], cc = conics[3 * g + 2];
        const T o = opac[g];
        const T pmin = T(box_power_min(b));
        const T* f = feat + int64_t(g) * D;
        const L pos1 = L(k - beg + 1);
        int s;
        const int nl = entry_window(b, x0, x1, s);
        rows_done += std::max(0, ry1 - ry0 + 1);
        lanes_done += int64_t(nl) * std::max(0, ry1 - ry0 + 1);
        const size_t rec0 = REC ? st.rec->n : 0;
        if (nl == 8) {
          fwd_entry<T, 8, DC, REC>(st, s, ry0, ry1, x0, y0, mx, my, ca, cb, cc, o, pmin, f, pos1, alive);
        } else if (split) {
          fwd_entry<T, 8, DC, REC>(st, 0, ry0, ry1, x0, y0, mx, my, ca, cb, cc, o, pmin, f, pos1, alive);
          fwd_entry<T, 8, DC, REC>(st, 8, ry0, ry1, x0, y0, mx, my, ca, cb, cc, o, pmin, f, pos1, alive);
        } else {
          fwd_entry<T, 16, DC, REC>(st, 0, ry0, ry1, x0, y0, mx, my, ca, cb, cc, o, pmin, f, pos1, alive);
        }
        if constexpr (REC) {
          ri->start[k] = int64_t(rec0);
          ri->count[k] = int64_t(st.rec->n - rec0);
          ri->thread[k] = thread;
        }
      }
      store_fwd_tile<T, L>(st.acc, st.trans, st.last, D, x0, x1, y0, y1, W, head, out, t_final, n_contrib, alpha,
                           depth);
    }
    g_lanes_fwd += lanes_done;
    g_rows_fwd += rows_done;
  });
  });
  g_calls_fwd += 1;
}

template <typename T>
struct BwdTile {
  T* trans;
  T* gt_tfin;  // dL/dT_final * T_final
  typename Lanes<T>::L* last;
  T* behind;
  T* gout;
  T* gf;  // [D][NL] this entry's feature gradients
  int D;
  Rec<T>* rec = nullptr;
};

// One list entry over rows ry0..ry1 of the NL-lane window at column s, back to front: writes the
// entry's 6 + D gradient slots and returns true, or returns false when no pixel took it. DC > 0:
// the channel count D as a constant, and the entry's feature gradients stay in registers across
// its rows (else in st.gf). Unrolled, GCC would fuse the first g_alpha sum's other product
// (-dL/dT_final * inv) instead of gdd * (...), as the loop does, so that product is kept rounded.
// GEOM false: the feature gradients alone (D slots), for fixed geometry; they are the same
// expressions as with GEOM, so the same bits, without dL/dalpha and the colour behind each pixel.
template <typename T, int NL, int DC = 0, bool GEOM = true, bool REC = false>
inline bool bwd_entry(const BwdTile<T>& st, int s, int ry0, int ry1, int x0, int y0, T mx, T my, T ca, T cb,
                      T cc, T o, T pmin, const T* f, typename Lanes<T>::L pos, T* slot,
                      T* lanes_out = nullptr) {
  typedef typename LanesN<T, NL>::V V;
  typedef typename LanesN<T, NL>::I I;
  const T alpha_min = T(1.0 / 255.0);
  const int D = DC > 0 ? DC : st.D;
  V gfr[DC > 0 ? DC : 1];  // DC > 0: this entry's feature gradients (zero until its first pixel)
  if constexpr (DC > 0)
    for (int d = 0; d < DC; ++d) gfr[d] = V{};
  V px;
  for (int i = 0; i < NL; ++i) px[i] = T(i) + T(x0 + s);
  const V dx = mx - px;
  const V qx = ca * dx * dx;
  V gmx{}, gmy{}, ga{}, gb{}, gc{}, go{};
  bool touched = false;
  auto step = [&](int r, const V& power, const I& maybe) __attribute__((always_inline)) {
    const int at = r * TILE + s;
    const T dy = my - T(y0 + r);
    const V gauss = exp_nonpos<T, NL>(power < T(0) ? power : V{});
    const V raw = o * gauss;
    const V alpha = raw < T(0.99) ? raw : V{} + T(0.99);
    const I ok = maybe & (power <= T(0)) & (alpha >= alpha_min);
    if (!any_lane(ok)) return;
    if (!touched) {
      touched = true;
      if constexpr (DC == 0) std::fill(st.gf, st.gf + size_t(D) * NL, T(0));
    }
    const V inv = ok ? T(1) / (T(1) - alpha) : V{};
    const V tr = load_v<V>(st.trans + at);
    const V t_before = tr * inv;
    store_v(st.trans + at, ok ? t_before : tr);
    const V w = alpha * t_before;  // 0 where not ok
    if constexpr (REC) st.rec->template add<NL>(at, ok, w);
    const T* gd = st.gout + at;
    V g_alpha{};  // GEOM: dL/dalpha, from dL/dT_final and each channel's colour behind
    if constexpr (GEOM) g_alpha = econsg::rounded(V(-load_v<V>(st.gt_tfin + at) * inv));
    T* bh = st.behind + at;
    for (int d = 0; d < D; ++d) {
      const V gdd = load_v<V>(gd + d * TILE_PIX);
      if constexpr (DC > 0)
        gfr[d] = gfr[d] + w * gdd;
      else
        store_v(st.gf + d * NL, load_v<V>(st.gf + d * NL) + w * gdd);
      if constexpr (GEOM) {
        const V bhd = load_v<V>(bh + d * TILE_PIX);
        g_alpha += gdd * (f[d] * t_before - bhd * inv);
        store_v(bh + d * TILE_PIX, bhd + w * f[d]);
      }
    }
    if constexpr (!GEOM) return;
    // where alpha was clamped to 0.99 it does not depend on o or the shape
    const V ga_i = (ok & (raw <= T(0.99))) ? g_alpha : V{};
    const V g_power = raw * ga_i;
    go += gauss * ga_i;
    gmx -= g_power * (ca * dx + cb * dy);
    gmy -= g_power * (cc * dy + cb * dx);
    ga -= T(0.5) * g_power * dx * dx;
    gb -= g_power * dx * dy;
    gc -= T(0.5) * g_power * dy * dy;
  };
  auto power_at = [&](int r) __attribute__((always_inline)) {
    const T dy = my - T(y0 + r);
    return V(T(-0.5) * (qx + cc * dy * dy) - cb * dx * dy);
  };
  auto maybe_at = [&](int r, const V& power) __attribute__((always_inline)) {
    return I((load_v<I>(st.last + r * TILE + s) > pos) & (power >= pmin));
  };
  // Rows in pairs: one branch on whether either row may draw, then each row's own test (fours, as
  // in the forward, ran slower here: a backward row step is heavier, and a row that cannot draw
  // would pay its exp). The rows run in the same order with the same expressions as one at a time,
  // so every sum adds the same terms in the same order: the results are the same bit for bit.
  int r = ry0;
  for (; r < ry1; r += 2) {
    const V power0 = power_at(r), power1 = power_at(r + 1);
    const I maybe0 = maybe_at(r, power0), maybe1 = maybe_at(r + 1, power1);
    if (!any_lane(maybe0 | maybe1)) continue;
    if (any_lane(maybe0)) step(r, power0, maybe0);
    if (any_lane(maybe1)) step(r + 1, power1, maybe1);
  }
  if (r == ry1) {
    const V power = power_at(r);
    const I maybe = maybe_at(r, power);
    if (any_lane(maybe)) step(r, power, maybe);
  }
  if (!touched) return false;
  constexpr int FB = GEOM ? 6 : 0;  // the first feature slot
  if (lanes_out) {  // the per-lane sums, FB + D vectors of NL lanes, for the caller to add
    if constexpr (GEOM) {
      store_v(lanes_out, gmx);
      store_v(lanes_out + NL, gmy);
      store_v(lanes_out + 2 * NL, ga);
      store_v(lanes_out + 3 * NL, gb);
      store_v(lanes_out + 4 * NL, gc);
      store_v(lanes_out + 5 * NL, go);
    }
    for (int d = 0; d < D; ++d) store_v(lanes_out + (FB + d) * NL, DC > 0 ? gfr[d] : load_v<V>(st.gf + d * NL));
    return true;
  }
  if constexpr (GEOM) {
    slot[0] = sum_window<T, NL>(gmx, s);
    slot[1] = sum_window<T, NL>(gmy, s);
    slot[2] = sum_window<T, NL>(ga, s);
    slot[3] = sum_window<T, NL>(gb, s);
    slot[4] = sum_window<T, NL>(gc, s);
    slot[5] = sum_window<T, NL>(go, s);
  }
  for (int d = 0; d < D; ++d) slot[FB + d] = sum_window<T, NL>(DC > 0 ? gfr[d] : load_v<V>(st.gf + d * NL), s);
  return true;
}

// The backward writes each (tile, list entry)'s gradient to its own slot and then sums every
// Gaussian's slots in tile order: the result is the same bit for bit whatever the thread count and
// whichever thread took which tile (per-thread accumulators summed afterwards are not: the tiles a
// thread takes vary from run to run, and float addition is not associative).
// REC (with GEOM false): also record every pair's weight as this walk recovers it (`recs`, `ri` as
// in forward_impl).
template <typename T, bool GEOM = true, bool REC = false>
void backward_impl(const T* means2d, const T* conics, const T* opac, const T* feat, int D, int64_t N,
                   const int64_t* offsets, const int32_t* ids, const int32_t* boxes, const T* t_final,
                   const int32_t* n_contrib, const T* g_out, const T* g_t, int W, int H, int n_tx, int n_ty,
                   T* g_means2d, T* g_conics, T* g_opac, T* g_feat, const Head<T>* head = nullptr,
                   Rec<T>* recs = nullptr, const RecIndex* ri = nullptr) {
  typedef typename Lanes<T>::V V;
  typedef typename Lanes<T>::I I;
  typedef typename Lanes<T>::L L;
  const int n_tiles = n_tx * n_ty;
  const int S = GEOM ? 6 + D : D;  // per-entry gradient slots: mx, my, a, b, c, o, features (GEOM)
  const int nt = num_threads_();
  const int64_t n_entries = offsets[n_tiles];
  std::unique_ptr<T[]> slots(new T[size_t(std::max<int64_t>(n_entries, 1)) * S]);  // every slot is written
  const std::vector<int> schedule = tile_schedule(offsets, n_tiles, nt);
  std::atomic<int> next_tile{0};
  std::barrier tiles_done(nt);
  const bool split = split_rows<T>();
  with_channels(D, [&](auto dc) {  // the channel count as a constant once a call, not per entry
  constexpr int DC = decltype(dc)::value;
  run_threads(nt, [&](int thread) {
    int64_t lanes_done = 0, rows_done = 0;
    std::vector<V> behind(size_t(TILE) * D), gout(size_t(TILE) * D), gf(D), trans(TILE), gt_tfin(TILE);
    std::vector<I> last(TILE);
    std::vector<T> halves(split ? size_t(2) * S * 8 : 0);  // the two windows' per-lane sums
    const BwdTile<T> st{reinterpret_cast<T*>(trans.data()), reinterpret_cast<T*>(gt_tfin.data()),
                        reinterpret_cast<L*>(last.data()), reinterpret_cast<T*>(behind.data()),
                        reinterpret_cast<T*>(gout.data()), reinterpret_cast<T*>(gf.data()), D,
                        REC ? recs + thread : nullptr};
    for (int next; (next = next_tile.fetch_add(1)) < n_tiles;) {
      const int tile = schedule[next];
      const int tx = tile % n_tx, ty = tile / n_tx;
      const int x0 = tx * TILE, y0 = ty * TILE;
      const int x1 = std::min(W, x0 + TILE) - 1, y1 = std::min(H, y0 + TILE) - 1;
      if constexpr (GEOM) std::fill(behind.begin(), behind.end(), V{});  // dL/dalpha's colour behind
      std::fill(gout.begin(), gout.end(), V{});
      for (int r = 0; r < TILE; ++r) {
        trans[r] = V{} + T(1);
        gt_tfin[r] = V{};
        last[r] = I{};  // pixels outside the image have no contributors
      }
      const int max_last = load_bwd_tile<T, L>(t_final, n_contrib, g_out, g_t, head, D, x0, x1, y0, y1, W, st.trans,
                                               st.gt_tfin, st.last, st.gout);
      const int64_t beg = offsets[tile], end = offsets[tile + 1];
      // entries behind every pixel's last contributor get no gradient
      std::fill(slots.get() + (beg + max_last) * S, slots.get() + end * S, T(0));
      for (int64_t k = beg + max_last - 1; k >= beg; --k) {
        if (k - PREFETCH_AHEAD >= beg) prefetch_entry(ids[k - PREFETCH_AHEAD], boxes, means2d, conics, opac, feat, D);
        T* s = slots.get() + k * S;
        const int32_t g = ids[k];
        const int32_t* b = boxes + BOX * g;
        if (b[1] < x0 || b[0] > x1) {
          std::fill(s, s + S, T(0));
          continue;
        }
        const int ry0 = std::max(y0, b[2]) - y0, ry1 = std::min(y1, b[3]) - y0;
        const L pos = L(k - beg);
        const T mx = means2d[2 * g], my = means2d[2 * g + 1];
        const T ca = conics[3 * g], cb = conics[3 * g + 1], cc = conics[3 * g + 2];
        const T o = opac[g];
        const T pmin = T(box_power_min(b));
        const T* f = feat + int64_t(g) * D;
        int w0;
        const int nl = entry_window(b, x0, x1, w0);
        rows_done += std::max(0, ry1 - ry0 + 1);
        lanes_done += int64_t(nl) * std::max(0, ry1 - ry0 + 1);
        bool touched;
        const size_t rec0 = REC ? st.rec->n : 0;
        if (nl == 8) {
          touched = bwd_entry<T, 8, DC, GEOM, REC>(st, w0, ry0, ry1, x0, y0, mx, my, ca, cb, cc, o, pmin, f, pos, s);
        } else if (split) {
          // two 8-lane windows; the 16-lane sum is the 8-lane tree of lane i + lane i + 8
          typedef typename LanesN<T, 8>::V V8;
          T* lo = halves.data();
          T* hi = lo + size_t(S) * 8;
          const bool t_lo = bwd_entry<T, 8, DC, GEOM, REC>(st, 0, ry0, ry1, x0, y0, mx, my, ca, cb, cc, o, pmin, f, pos, s, lo);
          const bool t_hi = bwd_entry<T, 8, DC, GEOM, REC>(st, 8, ry0, ry1, x0, y0, mx, my, ca, cb, cc, o, pmin, f, pos, s, hi);
          touched = t_lo || t_hi;
          if (touched) {
            if (!t_lo) std::fill(lo, lo + size_t(S) * 8, T(0));
            if (!t_hi) std::fill(hi, hi + size_t(S) * 8, T(0));
            for (int j = 0; j < S; ++j)
              s[j] = sum_window<T, 8>(V8(load_v<V8>(lo + j * 8) + load_v<V8>(hi + j * 8)), 0);
          }
        } else {
          touched = bwd_entry<T, 16, DC, GEOM, REC>(st, 0, ry0, ry1, x0, y0, mx, my, ca, cb, cc, o, pmin, f, pos, s);
        }
        if constexpr (REC) {
          ri->start[k] = int64_t(rec0);
          ri->count[k] = int64_t(st.rec->n - rec0);
          ri->thread[k] = thread;
        }
        if (!touched) std::fill(s, s + S, T(0));
      }
    }
    g_lanes_bwd += lanes_done;
    g_rows_bwd += rows_done;
    // Then each thread sums the slots of the Gaussians in its id range, in entry order: a
    // Gaussian's entries in tile order (tiles are numbered row-major, a Gaussian appears once per
    // tile), added one after the other to +0, whichever thread wrote them.
    tiles_done.arrive_and_wait();
    const int64_t lo = N * thread / nt, hi = N * (thread + 1) / nt;
    // without the head features go to g_feat [N, D]; with it to g_colors [N, D - 1], g_depths [N]
    // (GEOM; without GEOM the slots hold the features alone and there is no depth gradient)
    constexpr int FB = GEOM ? 6 : 0;  // the first feature slot
    const int C = head ? D - 1 : D;
    T* const g_cols = head ? head->g_colors : g_feat;
    const bool depths = GEOM && head;
    if constexpr (GEOM) {
      std::fill(g_means2d + 2 * lo, g_means2d + 2 * hi, T(0));
      std::fill(g_conics + 3 * lo, g_conics + 3 * hi, T(0));
      std::fill(g_opac + lo, g_opac + hi, T(0));
    }
    if (depths) std::fill(head->g_depths + lo, head->g_depths + hi, T(0));
    std::fill(g_cols + lo * C, g_cols + hi * C, T(0));
    for (int64_t k = 0; k < n_entries; ++k) {
      const int64_t g = ids[k];
      if (g < lo || g >= hi) continue;
      const T* sl = slots.get() + k * S;
      if constexpr (GEOM) {
        g_means2d[2 * g] += sl[0];
        g_means2d[2 * g + 1] += sl[1];
        for (int j = 0; j < 3; ++j) g_conics[3 * g + j] += sl[2 + j];
        g_opac[g] += sl[5];
      }
      T* gf = g_cols + g * C;
      for (int d = 0; d < C; ++d) gf[d] += sl[FB + d];
      if (depths) head->g_depths[g] += sl[FB + C];
    }
  });
  });
  g_calls_bwd += 1;
}

void check_cpu(const at::Tensor& t, const char* name) {
  TORCH_CHECK(!t.is_cuda(), "raster ext: ", name, " must be a CPU tensor");
  TORCH_CHECK(t.is_contiguous(), "raster ext: ", name, " must be contiguous");
}

}  // namespace

// The tile binning alone -> (offsets, ids, boxes): per-tile lists in depth order and each
// Gaussian's reach box. `forward` is bin + forward_binned; a caller that composites the same
// projected Gaussians many times (fixed geometry: semantic/rendering.py FrozenRenderer) bins once.
std::vector<at::Tensor> bin(at::Tensor means2d, at::Tensor conics, at::Tensor opac, at::Tensor rect,
                            at::Tensor order, int64_t W, int64_t H) {
  for (auto* t : {&means2d, &conics, &opac, &rect, &order}) check_cpu(*t, "input");
  TORCH_CHECK(rect.scalar_type() == at::kInt && order.scalar_type() == at::kLong,
              "raster ext: rect must be int32 and order int64");
  TORCH_CHECK(conics.scalar_type() == means2d.scalar_type() && opac.scalar_type() == means2d.scalar_type(),
              "raster ext: means2d, conics and opacities must share a dtype");
  const int n_tx = int((W + TILE - 1) / TILE), n_ty = int((H + TILE - 1) / TILE);
  auto off_t = at::empty({int64_t(n_tx) * n_ty + 1}, at::kLong);
  at::Tensor ids_t;
  auto boxes = at::zeros({means2d.size(0), BOX}, means2d.options().dtype(at::kInt));
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "raster_bin", [&] {
    build_lists<scalar_t>(rect.data_ptr<int32_t>(), order.data_ptr<int64_t>(), order.numel(), n_tx, n_ty,
                          conics.data_ptr<scalar_t>(), means2d.data_ptr<scalar_t>(), opac.data_ptr<scalar_t>(),
                          means2d.size(0), boxes.data_ptr<int32_t>(), off_t.data_ptr<int64_t>(), ids_t);
  });
  return {off_t, ids_t, boxes};
}

// Compositing over a binning from `bin` (the same Gaussians) -> (out, t_final, n_contrib).
std::vector<at::Tensor> forward_binned(at::Tensor means2d, at::Tensor conics, at::Tensor opac, at::Tensor feat,
                                       at::Tensor offsets, at::Tensor ids, at::Tensor boxes, int64_t W, int64_t H) {
  for (auto* t : {&means2d, &conics, &opac, &feat, &offsets, &ids, &boxes}) check_cpu(*t, "input");
  const int n_tx = int((W + TILE - 1) / TILE), n_ty = int((H + TILE - 1) / TILE);
  TORCH_CHECK(offsets.scalar_type() == at::kLong && offsets.numel() == int64_t(n_tx) * n_ty + 1 &&
                  ids.scalar_type() == at::kInt && boxes.scalar_type() == at::kInt &&
                  boxes.numel() == means2d.size(0) * BOX,
              "raster ext: the binning does not fit these Gaussians and this image size");
  TORCH_CHECK(feat.scalar_type() == means2d.scalar_type(), "raster ext: features must share means2d's dtype");
  const int D = int(feat.size(1));
  auto opts = feat.options();
  auto out = at::empty({H, W, D}, opts);
  auto t_final = at::empty({H, W}, opts);
  auto n_contrib = at::empty({H, W}, opts.dtype(at::kInt));
  AT_DISPATCH_FLOATING_TYPES(feat.scalar_type(), "raster_forward", [&] {
    forward_impl<scalar_t>(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(), opac.data_ptr<scalar_t>(),
                           feat.data_ptr<scalar_t>(), D, offsets.data_ptr<int64_t>(), ids.data_ptr<int32_t>(),
                           boxes.data_ptr<int32_t>(), int(W), int(H), n_tx, n_ty, out.data_ptr<scalar_t>(),
                           t_final.data_ptr<scalar_t>(), n_contrib.data_ptr<int32_t>());
  });
  return {out, t_final, n_contrib};
}

std::vector<at::Tensor> forward(at::Tensor means2d, at::Tensor conics, at::Tensor opac,
                                   at::Tensor feat, at::Tensor rect, at::Tensor order,
                                   int64_t W, int64_t H) {
  for (auto* t : {&means2d, &conics, &opac, &feat, &rect, &order}) check_cpu(*t, "input");
  auto binning = bin(means2d, conics, opac, rect, order, W, H);
  auto res = forward_binned(means2d, conics, opac, feat, binning[0], binning[1], binning[2], W, H);
  return {res[0], res[1], res[2], binning[0], binning[1], binning[2]};
}

std::vector<at::Tensor> backward(at::Tensor means2d, at::Tensor conics, at::Tensor opac,
                                    at::Tensor feat, at::Tensor offsets, at::Tensor ids,
                                    at::Tensor boxes, at::Tensor t_final, at::Tensor n_contrib, at::Tensor g_out,
                                    at::Tensor g_t, int64_t W, int64_t H) {
  const int n_tx = int((W + TILE - 1) / TILE), n_ty = int((H + TILE - 1) / TILE);
  const int64_t N = means2d.size(0);
  const int D = int(feat.size(1));
  auto g_means2d = at::empty_like(means2d);
  auto g_conics = at::empty_like(conics);
  auto g_opac = at::empty_like(opac);
  auto g_feat = at::empty_like(feat);
  AT_DISPATCH_FLOATING_TYPES(feat.scalar_type(), "raster_backward", [&] {
    backward_impl<scalar_t>(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(), opac.data_ptr<scalar_t>(),
                            feat.data_ptr<scalar_t>(), D, N, offsets.data_ptr<int64_t>(), ids.data_ptr<int32_t>(),
                            boxes.data_ptr<int32_t>(), t_final.data_ptr<scalar_t>(), n_contrib.data_ptr<int32_t>(),
                            g_out.to(feat.scalar_type()).contiguous().data_ptr<scalar_t>(),
                            g_t.to(feat.scalar_type()).contiguous().data_ptr<scalar_t>(), int(W), int(H), n_tx, n_ty,
                            g_means2d.data_ptr<scalar_t>(), g_conics.data_ptr<scalar_t>(), g_opac.data_ptr<scalar_t>(),
                            g_feat.data_ptr<scalar_t>());
  });
  return {g_means2d, g_conics, g_opac, g_feat};
}

// The feature gradient alone (fixed geometry: semantic/rendering.py FrozenRenderer) -> g_features,
// the same bits as `backward`'s.
at::Tensor backward_features(at::Tensor means2d, at::Tensor conics, at::Tensor opac, at::Tensor feat,
                             at::Tensor offsets, at::Tensor ids, at::Tensor boxes, at::Tensor t_final,
                             at::Tensor n_contrib, at::Tensor g_out, int64_t W, int64_t H) {
  for (auto* t : {&means2d, &conics, &opac, &feat, &offsets, &ids, &boxes, &t_final, &n_contrib}) check_cpu(*t, "input");
  const int n_tx = int((W + TILE - 1) / TILE), n_ty = int((H + TILE - 1) / TILE);
  const int64_t N = means2d.size(0);
  const int D = int(feat.size(1));
  TORCH_CHECK(offsets.numel() == int64_t(n_tx) * n_ty + 1 && boxes.numel() == N * BOX && t_final.numel() == W * H &&
                  n_contrib.numel() == W * H && g_out.numel() == W * H * D,
              "raster ext: backward_features' inputs do not fit these Gaussians and this image size");
  auto g_feat = at::empty_like(feat);
  AT_DISPATCH_FLOATING_TYPES(feat.scalar_type(), "raster_backward_features", [&] {
    backward_impl<scalar_t, false>(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(),
                                   opac.data_ptr<scalar_t>(), feat.data_ptr<scalar_t>(), D, N,
                                   offsets.data_ptr<int64_t>(), ids.data_ptr<int32_t>(), boxes.data_ptr<int32_t>(),
                                   t_final.data_ptr<scalar_t>(), n_contrib.data_ptr<int32_t>(),
                                   g_out.to(feat.scalar_type()).contiguous().data_ptr<scalar_t>(), nullptr, int(W),
                                   int(H), n_tx, n_ty, nullptr, nullptr, nullptr, g_feat.data_ptr<scalar_t>());
  });
  return g_feat;
}

// ---- Record and replay: compositing fixed geometry many times (semantic/rendering.py FrozenRenderer)
//
// With the geometry fixed, the blending weight w = alpha T of every (pixel, list entry) pair is the
// same at every step; only the features change. `forward_record` and `backward_record` are the
// forward kernel and the feature-only backward kernel of a view's first step, which also keep each
// drawn pair's weight as that walk computes it: the forward's alpha T, and the backward's alpha T
// recovered by division (they may differ in the last bit, so both are kept). `replay_forward` then composites features as
// acc + w f, entry by entry in list order, and `replay_backward` sums w dL/dout per entry and tile
// column in the backward's row order, adds the columns in the kernels' lane tree, and every
// Gaussian's entries in tile order: the same expressions in the same order as the kernels, so the
// same bits (tests/semantic/test_frozen_replay.py holds them to torch.equal), without the exp, the
// powers and the row tests. Float only, up to 8 REPLAY_MAX_BLOCKS channels.

namespace {

// The threads' records -> (offsets [E + 1], pixels [P], weights [P]) in entry order.
template <typename T>
std::vector<at::Tensor> gather_records(const std::vector<Rec<T>>& recs, const std::vector<int64_t>& start,
                                       const std::vector<int64_t>& count, const std::vector<int32_t>& thread,
                                       at::ScalarType dtype) {
  const int64_t E = int64_t(count.size());
  auto off_t = at::empty({E + 1}, at::kLong);
  int64_t* off = off_t.data_ptr<int64_t>();
  off[0] = 0;
  for (int64_t k = 0; k < E; ++k) off[k + 1] = off[k] + count[k];
  auto pix_t = at::empty({off[E]}, at::kByte);
  auto w_t = at::empty({off[E]}, at::TensorOptions().dtype(dtype));
  uint8_t* pix = pix_t.data_ptr<uint8_t>();
  T* w = w_t.data_ptr<T>();
  for (int64_t k = 0; k < E; ++k) {
    if (!count[k]) continue;
    const Rec<T>& r = recs[size_t(thread[k])];
    std::memcpy(pix + off[k], r.pix.get() + start[k], size_t(count[k]));
    std::memcpy(w + off[k], r.w.get() + start[k], size_t(count[k]) * sizeof(T));
  }
  return {off_t, pix_t, w_t};
}

// c + a b as the kernels' contracted `c + a * b` computes it: one fused multiply-add where the
// build has FMA. Written out because GCC does not contract it in every loop (it left a lane sum kept
// in a register as a multiply and an add, a different rounding).
inline LanesN<float, 8>::V fmadd8(float a, LanesN<float, 8>::V b, LanesN<float, 8>::V c) {
#if defined(__FMA__)
  __m256 bv, cv;
  std::memcpy(&bv, &b, sizeof(bv));
  std::memcpy(&cv, &c, sizeof(cv));
  const __m256 r = _mm256_fmadd_ps(_mm256_set1_ps(a), bv, cv);
  LanesN<float, 8>::V out;
  std::memcpy(&out, &r, sizeof(out));
  return out;
#else
  return c + a * b;
#endif
}

// One recording walk's state: a record per thread, and where each list entry's pairs went.
struct Recording {
  std::vector<Rec<float>> recs;
  std::vector<int64_t> start, count;
  std::vector<int32_t> thread;
  RecIndex ri;
  explicit Recording(int64_t E)
      : recs(static_cast<size_t>(num_threads_())), start(size_t(E), 0), count(size_t(E), 0), thread(size_t(E), 0),
        ri{start.data(), count.data(), thread.data()} {
    for (auto& r : recs) r.grow(size_t(32 * E / int64_t(recs.size())));  // about the pairs an entry draws
  }
  std::vector<at::Tensor> gather() const { return gather_records<float>(recs, start, count, thread, at::kFloat); }
};

// Channels run in blocks of 8 floats (rows padded with zeros to 8 nb), one 8-lane vector op a block
// and a pair: every lane the same product and sum as alone, the padding lanes dropped. NB > 0: the
// block count as a constant (the channel counts with_channels unrolls), else `nb` at run time.
constexpr int REPLAY_MAX_BLOCKS = 4;  // up to 32 channels (raster/_ext.py REPLAY_MAX_CHANNELS)

template <int DC>
constexpr int replay_blocks() {
  return DC > 0 ? (DC + 7) / 8 : 0;
}

template <int DC>
inline int replay_stride(int D) {  // floats a padded row takes
  return 8 * (DC > 0 ? replay_blocks<DC>() : (D + 7) / 8);
}

// rows [n][D] -> [n][8 nb] with zero padding
template <typename T>
std::unique_ptr<T[]> padded_rows(const T* rows, int64_t n, int D, int stride) {
  std::unique_ptr<T[]> out(new T[size_t(std::max<int64_t>(n, 1)) * stride]);
  T* o = out.get();
  for (int64_t i = 0; i < n; ++i) {
    for (int d = 0; d < D; ++d) o[i * stride + d] = rows[i * D + d];
    for (int d = D; d < stride; ++d) o[i * stride + d] = T(0);
  }
  return out;
}

template <int DC>
void replay_forward_impl(const float* feat, int D, int64_t N, const int64_t* offsets, const int32_t* ids,
                         const int64_t* off, const uint8_t* pix, const float* w, int W, int H, int n_tx, int n_ty,
                         float* out) {
  typedef LanesN<float, 8>::V V8;
  constexpr int NB = replay_blocks<DC>();
  const int stride = replay_stride<DC>(D), nb = stride / 8;
  const std::unique_ptr<float[]> fpad = padded_rows(feat, N, D, stride);
  const float* const fp = fpad.get();
  const int n_tiles = n_tx * n_ty;
  const int nt = std::max(1, std::min(num_threads_(), n_tiles));
  std::atomic<int> next_tile{0};
  run_threads(nt, [&](int) {
    std::vector<float> acc(size_t(TILE_PIX) * stride);  // [pixel][8 nb]
    float* const a0 = acc.data();
    for (int tile; (tile = next_tile.fetch_add(1)) < n_tiles;) {
      const int tx = tile % n_tx, ty = tile / n_tx;
      const int x0 = tx * TILE, y0 = ty * TILE;
      const int x1 = std::min(W, x0 + TILE) - 1, y1 = std::min(H, y0 + TILE) - 1;
      std::fill(acc.begin(), acc.end(), 0.0f);
      for (int64_t k = offsets[tile]; k < offsets[tile + 1]; ++k) {
        // locals: store_v writes through memcpy, which may alias anything, so a bound or a base read
        // through a reference or a pointer would be reloaded after every store
        const float* const f = fp + int64_t(ids[k]) * stride;
        const int64_t p0 = off[k], p1 = off[k + 1];
        V8 fv[REPLAY_MAX_BLOCKS];
        for (int j = 0; j < (NB > 0 ? NB : nb); ++j) fv[j] = load_v<V8>(f + 8 * j);
        for (int64_t p = p0; p < p1; ++p) {
          float* a = a0 + size_t(pix[p]) * stride;
          const float wp = w[p];
          for (int j = 0; j < (NB > 0 ? NB : nb); ++j) store_v(a + 8 * j, fmadd8(wp, fv[j], load_v<V8>(a + 8 * j)));
        }
      }
      for (int py = y0; py <= y1; ++py)
        for (int px_ = x0; px_ <= x1; ++px_) {
          const int at = (py - y0) * TILE + px_ - x0;
          std::memcpy(out + (int64_t(py) * W + px_) * D, a0 + size_t(at) * stride, sizeof(float) * size_t(D));
        }
    }
  });
}

template <int DC>
void replay_backward_impl(const float* g_out, int D, int64_t N, const int64_t* offsets, const int32_t* ids,
                          const int64_t* off, const uint8_t* pix, const float* w, int W, int H, int n_tx, int n_ty,
                          float* g_feat) {
  typedef LanesN<float, 8>::V V8;
  constexpr int NB = replay_blocks<DC>();
  const int stride = replay_stride<DC>(D), nb = stride / 8;
  const std::unique_ptr<float[]> gpad = padded_rows(g_out, int64_t(H) * W, D, stride);
  const float* const gp = gpad.get();
  const int n_tiles = n_tx * n_ty;
  const int64_t n_entries = offsets[n_tiles];
  std::unique_ptr<float[]> slots(new float[size_t(std::max<int64_t>(n_entries, 1)) * D]);
  const int nt = num_threads_();
  std::atomic<int> next_tile{0};
  std::barrier tiles_done(nt);
  run_threads(nt, [&](int thread) {
    // [2][16][8 nb]: two entries' per-lane sums, one lane per tile column
    std::vector<float> lanes(size_t(2) * 16 * stride);
    for (int tile; (tile = next_tile.fetch_add(1)) < n_tiles;) {
      const int tx = tile % n_tx, ty = tile / n_tx;
      const int x0 = tx * TILE, y0 = ty * TILE;
      const int64_t row_step = int64_t(W) * stride;
      const float* const g0 = gp + (int64_t(y0) * W + x0) * stride;
      // one pair: its lane (tile column) += w dL/dout, as a multiply-add per block
      auto pair_step = [&](float* lb, int64_t p) __attribute__((always_inline)) {
        const int at = pix[p], col = at & (TILE - 1), row = at >> 4;
        const float wp = w[p];
        const float* g = g0 + row * row_step + col * stride;
        float* l = lb + size_t(col) * stride;
        for (int j = 0; j < (NB > 0 ? NB : nb); ++j)
          store_v(l + 8 * j, fmadd8(wp, load_v<V8>(g + 8 * j), load_v<V8>(l + 8 * j)));
      };
      // The kernels' lane tree (sum_lanes, sum_window; either window of the split path):
      // ((m0 + m4) + (m2 + m6)) + ((m1 + m5) + (m3 + m7)) with m_i = column i + column i + 8. An
      // 8-lane window holds one column of each such pair and its rotation by s puts column c at
      // place c mod 8, so its sum is this one with a +0 added to each m_i: the same value (a
      // zero's sign aside, which the per-Gaussian sums from +0 drop). a + b == b + a, so the
      // operands' order does not matter either.
      auto tree = [&](const float* lb, float* sl) __attribute__((always_inline)) {
        for (int j = 0; j < (NB > 0 ? NB : nb); ++j) {
          auto m = [&](int i) {
            return V8(load_v<V8>(lb + size_t(i) * stride + 8 * j) + load_v<V8>(lb + size_t(i + 8) * stride + 8 * j));
          };
          const V8 sum = V8(V8(m(0) + m(4)) + V8(m(2) + m(6))) + V8(V8(m(1) + m(5)) + V8(m(3) + m(7)));
          for (int d = 8 * j; d < std::min(D, 8 * j + 8); ++d) sl[d] = sum[d - 8 * j];
        }
      };
      // Entries two at a time, their pairs interleaved: one lane's sum is a chain of dependent
      // multiply-adds (through memory), and the other entry's chain runs beside it.
      const int64_t beg = offsets[tile], end = offsets[tile + 1];
      for (int64_t k = beg; k < end; k += 2) {
        const int64_t k2 = std::min(k + 1, end - 1);  // the second entry, or the first again
        const int64_t a0 = off[k], a1 = off[k + 1];  // locals: see replay_forward_impl
        const int64_t b0 = k2 > k ? off[k2] : 0, b1 = k2 > k ? off[k2 + 1] : 0;
        float* const la = lanes.data();
        float* const lb2 = lanes.data() + size_t(16) * stride;
        std::fill(la, la + size_t(32) * stride, 0.0f);
        const int64_t common = std::min(a1 - a0, b1 - b0);
        for (int64_t i = 0; i < common; ++i) {
          pair_step(la, a0 + i);
          pair_step(lb2, b0 + i);
        }
        for (int64_t p = a0 + common; p < a1; ++p) pair_step(la, p);
        for (int64_t p = b0 + common; p < b1; ++p) pair_step(lb2, p);
        tree(la, slots.get() + k * D);  // an entry with no pair gets +0 from its zero lanes
        if (k2 > k) tree(lb2, slots.get() + k2 * D);
      }
    }
    tiles_done.arrive_and_wait();
    const int64_t lo = N * thread / nt, hi = N * (thread + 1) / nt;  // as backward_impl sums them
    std::fill(g_feat + lo * D, g_feat + hi * D, 0.0f);
    for (int64_t k = 0; k < n_entries; ++k) {
      const int64_t g = ids[k];
      if (g < lo || g >= hi) continue;
      const float* sl = slots.get() + k * D;
      float* gf = g_feat + g * D;
      for (int d = 0; d < D; ++d) gf[d] += sl[d];
    }
  });
}

}  // namespace

// forward_binned's (out, t_final, n_contrib), and the view's forward pair weights as it computes
// them -> (offsets [E + 1] over the list entries, tile pixels [P], weights [P]). Float only.
std::vector<at::Tensor> forward_record(at::Tensor means2d, at::Tensor conics, at::Tensor opac, at::Tensor feat,
                                       at::Tensor offsets, at::Tensor ids, at::Tensor boxes, int64_t W, int64_t H) {
  for (auto* t : {&means2d, &conics, &opac, &feat, &offsets, &ids, &boxes}) check_cpu(*t, "input");
  const int n_tx = int((W + TILE - 1) / TILE), n_ty = int((H + TILE - 1) / TILE);
  TORCH_CHECK(means2d.scalar_type() == at::kFloat && conics.scalar_type() == at::kFloat &&
                  opac.scalar_type() == at::kFloat && feat.scalar_type() == at::kFloat && feat.dim() == 2,
              "raster ext: forward_record takes float32 Gaussians and features");
  TORCH_CHECK(offsets.scalar_type() == at::kLong && offsets.numel() == int64_t(n_tx) * n_ty + 1 &&
                  ids.scalar_type() == at::kInt && boxes.scalar_type() == at::kInt &&
                  boxes.numel() == means2d.size(0) * BOX,
              "raster ext: the binning does not fit these Gaussians and this image size");
  const int D = int(feat.size(1));
  const int64_t E = ids.numel();
  auto out = at::empty({H, W, D}, feat.options());
  auto t_final = at::empty({H, W}, feat.options());
  auto n_contrib = at::empty({H, W}, feat.options().dtype(at::kInt));
  Recording rec(E);
  forward_impl<float, true>(means2d.data_ptr<float>(), conics.data_ptr<float>(), opac.data_ptr<float>(),
                            feat.data_ptr<float>(), D, offsets.data_ptr<int64_t>(), ids.data_ptr<int32_t>(),
                            boxes.data_ptr<int32_t>(), int(W), int(H), n_tx, n_ty, out.data_ptr<float>(),
                            t_final.data_ptr<float>(), n_contrib.data_ptr<int32_t>(), nullptr, nullptr, nullptr,
                            rec.recs.data(), &rec.ri);
  auto got = rec.gather();
  return {out, t_final, n_contrib, got[0], got[1], got[2]};
}

// backward_features' dL/dfeatures, and the view's backward pair weights as it recovers them ->
// (g_features, offsets [E + 1], tile pixels [Q], weights [Q]). Float only.
std::vector<at::Tensor> backward_record(at::Tensor means2d, at::Tensor conics, at::Tensor opac, at::Tensor feat,
                                        at::Tensor offsets, at::Tensor ids, at::Tensor boxes, at::Tensor t_final,
                                        at::Tensor n_contrib, at::Tensor g_out, int64_t W, int64_t H) {
  for (auto* t : {&means2d, &conics, &opac, &feat, &offsets, &ids, &boxes, &t_final, &n_contrib}) check_cpu(*t, "input");
  const int n_tx = int((W + TILE - 1) / TILE), n_ty = int((H + TILE - 1) / TILE);
  const int64_t N = means2d.size(0);
  const int D = int(feat.size(1));
  TORCH_CHECK(means2d.scalar_type() == at::kFloat && feat.scalar_type() == at::kFloat,
              "raster ext: backward_record takes float32 Gaussians and features");
  TORCH_CHECK(offsets.numel() == int64_t(n_tx) * n_ty + 1 && boxes.numel() == N * BOX && t_final.numel() == W * H &&
                  n_contrib.numel() == W * H && g_out.numel() == W * H * D,
              "raster ext: backward_record's inputs do not fit these Gaussians and this image size");
  const int64_t E = ids.numel();
  auto g_feat = at::empty_like(feat);
  Recording rec(E);
  backward_impl<float, false, true>(means2d.data_ptr<float>(), conics.data_ptr<float>(), opac.data_ptr<float>(),
                                    feat.data_ptr<float>(), D, N, offsets.data_ptr<int64_t>(), ids.data_ptr<int32_t>(),
                                    boxes.data_ptr<int32_t>(), t_final.data_ptr<float>(),
                                    n_contrib.data_ptr<int32_t>(), g_out.to(at::kFloat).contiguous().data_ptr<float>(),
                                    nullptr, int(W), int(H), n_tx, n_ty, nullptr, nullptr, nullptr,
                                    g_feat.data_ptr<float>(), nullptr, rec.recs.data(), &rec.ri);
  auto got = rec.gather();
  return {g_feat, got[0], got[1], got[2]};
}

// Features [N, D] composited over a view's recorded forward weights -> [H, W, D], the bits of
// forward_binned's out.
at::Tensor replay_forward(at::Tensor feat, at::Tensor offsets, at::Tensor ids, at::Tensor off, at::Tensor pix,
                          at::Tensor w, int64_t W, int64_t H) {
  for (auto* t : {&feat, &offsets, &ids, &off, &pix, &w}) check_cpu(*t, "input");
  const int n_tx = int((W + TILE - 1) / TILE), n_ty = int((H + TILE - 1) / TILE);
  TORCH_CHECK(feat.scalar_type() == at::kFloat && feat.dim() == 2 && w.scalar_type() == at::kFloat &&
                  pix.scalar_type() == at::kByte && off.scalar_type() == at::kLong &&
                  offsets.numel() == int64_t(n_tx) * n_ty + 1 && off.numel() == ids.numel() + 1 &&
                  pix.numel() == w.numel(),
              "raster ext: replay_forward's inputs do not fit one record of this image size");
  const int D = int(feat.size(1));
  TORCH_CHECK(D >= 1 && D <= 8 * REPLAY_MAX_BLOCKS, "raster ext: replay_forward takes 1 to ", 8 * REPLAY_MAX_BLOCKS,
              " channels, got ", D);
  auto out = at::empty({H, W, D}, feat.options());
  with_channels(D, [&](auto dc) {
    replay_forward_impl<decltype(dc)::value>(feat.data_ptr<float>(), D, feat.size(0), offsets.data_ptr<int64_t>(),
                                                    ids.data_ptr<int32_t>(), off.data_ptr<int64_t>(),
                                                    pix.data_ptr<uint8_t>(), w.data_ptr<float>(), int(W), int(H), n_tx,
                                                    n_ty, out.data_ptr<float>());
  });
  return out;
}

// dL/dout [H, W, D] over a view's recorded backward weights -> dL/dfeatures [N, D], the bits of
// backward_features'.
at::Tensor replay_backward(at::Tensor g_out, int64_t N, at::Tensor offsets, at::Tensor ids, at::Tensor off,
                           at::Tensor pix, at::Tensor w, int64_t W, int64_t H) {
  g_out = g_out.contiguous();
  for (auto* t : {&g_out, &offsets, &ids, &off, &pix, &w}) check_cpu(*t, "input");
  const int n_tx = int((W + TILE - 1) / TILE), n_ty = int((H + TILE - 1) / TILE);
  TORCH_CHECK(g_out.scalar_type() == at::kFloat && g_out.dim() == 3 && g_out.size(0) == H && g_out.size(1) == W &&
                  w.scalar_type() == at::kFloat && pix.scalar_type() == at::kByte && off.scalar_type() == at::kLong &&
                  offsets.numel() == int64_t(n_tx) * n_ty + 1 && off.numel() == ids.numel() + 1 &&
                  pix.numel() == w.numel(),
              "raster ext: replay_backward's inputs do not fit one record of this image size");
  const int D = int(g_out.size(2));
  TORCH_CHECK(D >= 1 && D <= 8 * REPLAY_MAX_BLOCKS, "raster ext: replay_backward takes 1 to ", 8 * REPLAY_MAX_BLOCKS,
              " channels, got ", D);
  auto g_feat = at::empty({N, D}, g_out.options());
  with_channels(D, [&](auto dc) {
    replay_backward_impl<decltype(dc)::value>(g_out.data_ptr<float>(), D, N, offsets.data_ptr<int64_t>(),
                                                     ids.data_ptr<int32_t>(), off.data_ptr<int64_t>(),
                                                     pix.data_ptr<uint8_t>(),
                                                     w.data_ptr<float>(), int(W), int(H), n_tx, n_ty,
                                                     g_feat.data_ptr<float>());
  });
  return g_feat;
}

// raster.render's whole compositing head (raster/_ext.py `_CompositeTiles`): features' last channel
// is depth -> (image [H, W, D - 1] over the optional background [D - 1], alpha [H, W], expected
// depth [H, W], t_final, n_contrib, offsets, ids, boxes).
std::vector<at::Tensor> composite_forward(at::Tensor means2d, at::Tensor conics, at::Tensor opac, at::Tensor feat,
                                          at::Tensor rect, at::Tensor order, int64_t W, int64_t H,
                                          std::optional<at::Tensor> background) {
  for (auto* t : {&means2d, &conics, &opac, &feat, &rect, &order}) check_cpu(*t, "input");
  TORCH_CHECK(feat.scalar_type() == means2d.scalar_type() && feat.dim() == 2 && feat.size(1) >= 2,
              "raster ext: composite features must be [N, C + 1] (colours and depth) of means2d's dtype");
  const int D = int(feat.size(1));
  if (background) {
    check_cpu(*background, "background");
    TORCH_CHECK(background->scalar_type() == feat.scalar_type() && background->numel() == D - 1,
                "raster ext: background must have the colours' channel count and dtype");
  }
  auto binning = bin(means2d, conics, opac, rect, order, W, H);
  const int n_tx = int((W + TILE - 1) / TILE), n_ty = int((H + TILE - 1) / TILE);
  auto opts = feat.options();
  auto image = at::empty({H, W, D - 1}, opts);
  auto alpha = at::empty({H, W}, opts);
  auto depth = at::empty({H, W}, opts);
  auto t_final = at::empty({H, W}, opts);
  auto n_contrib = at::empty({H, W}, opts.dtype(at::kInt));
  AT_DISPATCH_FLOATING_TYPES(feat.scalar_type(), "raster_composite_forward", [&] {
    Head<scalar_t> head;
    if (background) head.background = background->data_ptr<scalar_t>();
    forward_impl<scalar_t>(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(), opac.data_ptr<scalar_t>(),
                           feat.data_ptr<scalar_t>(), D, binning[0].data_ptr<int64_t>(), binning[1].data_ptr<int32_t>(),
                           binning[2].data_ptr<int32_t>(), int(W), int(H), n_tx, n_ty, image.data_ptr<scalar_t>(),
                           t_final.data_ptr<scalar_t>(), n_contrib.data_ptr<int32_t>(), &head,
                           alpha.data_ptr<scalar_t>(), depth.data_ptr<scalar_t>());
  });
  return {image, alpha, depth, t_final, n_contrib, binning[0], binning[1], binning[2]};
}

// The backward of composite_forward from the head's output gradients (each optional; g_t_bg is
// dL/dimage . background, summed by the caller) -> (g_means2d, g_conics, g_opac, g_colors [N, C],
// g_depths [N]).
template <bool GEOM>
std::vector<at::Tensor> composite_backward_impl(at::Tensor means2d, at::Tensor conics, at::Tensor opac, at::Tensor feat,
                                                at::Tensor offsets, at::Tensor ids, at::Tensor boxes, at::Tensor t_final,
                                                at::Tensor n_contrib, at::Tensor depth, std::optional<at::Tensor> g_image,
                                                std::optional<at::Tensor> g_alpha, std::optional<at::Tensor> g_depth,
                                                std::optional<at::Tensor> g_t_bg, int64_t W, int64_t H) {
  for (auto* t : {&means2d, &conics, &opac, &feat, &offsets, &ids, &boxes, &t_final, &n_contrib, &depth})
    check_cpu(*t, "input");
  const int n_tx = int((W + TILE - 1) / TILE), n_ty = int((H + TILE - 1) / TILE);
  const int64_t N = means2d.size(0);
  const int D = int(feat.size(1));
  TORCH_CHECK(D >= 2 && offsets.numel() == int64_t(n_tx) * n_ty + 1 && t_final.numel() == W * H &&
                  depth.numel() == W * H && n_contrib.numel() == W * H,
              "raster ext: composite_backward's inputs do not fit this image size");
  auto check_grad = [&](const std::optional<at::Tensor>& g, int64_t numel, const char* name) {
    if (!g) return;
    check_cpu(*g, name);
    TORCH_CHECK(g->scalar_type() == feat.scalar_type() && g->numel() == numel, "raster ext: ", name,
                " must match the output's size and dtype");
  };
  check_grad(g_image, W * H * (D - 1), "g_image");
  check_grad(g_alpha, W * H, "g_alpha");
  check_grad(g_depth, W * H, "g_depth");
  check_grad(g_t_bg, W * H, "g_t_bg");
  at::Tensor g_means2d, g_conics, g_opac, g_depths;
  if constexpr (GEOM) {
    g_means2d = at::empty_like(means2d);
    g_conics = at::empty_like(conics);
    g_opac = at::empty_like(opac);
    g_depths = at::empty({N}, feat.options());
  }
  auto g_colors = at::empty({N, D - 1}, feat.options());
  AT_DISPATCH_FLOATING_TYPES(feat.scalar_type(), "raster_composite_backward", [&] {
    auto ptr = [](const std::optional<at::Tensor>& g) -> const scalar_t* {
      return g ? g->data_ptr<scalar_t>() : nullptr;
    };
    Head<scalar_t> head;
    head.g_image = ptr(g_image);
    head.g_alpha = ptr(g_alpha);
    head.g_depth = ptr(g_depth);
    head.g_t_bg = ptr(g_t_bg);
    head.depth = depth.data_ptr<scalar_t>();
    head.g_colors = g_colors.data_ptr<scalar_t>();
    auto out = [&](at::Tensor& t) { return GEOM ? t.data_ptr<scalar_t>() : nullptr; };
    head.g_depths = out(g_depths);
    backward_impl<scalar_t, GEOM>(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(),
                                  opac.data_ptr<scalar_t>(), feat.data_ptr<scalar_t>(), D, N,
                                  offsets.data_ptr<int64_t>(), ids.data_ptr<int32_t>(), boxes.data_ptr<int32_t>(),
                                  t_final.data_ptr<scalar_t>(), n_contrib.data_ptr<int32_t>(), nullptr, nullptr,
                                  int(W), int(H), n_tx, n_ty, out(g_means2d), out(g_conics), out(g_opac), nullptr,
                                  &head);
  });
  if (!GEOM) return {g_colors};
  return {g_means2d, g_conics, g_opac, g_colors, g_depths};
}
std::vector<at::Tensor> composite_backward(at::Tensor means2d, at::Tensor conics, at::Tensor opac, at::Tensor feat,
                                           at::Tensor offsets, at::Tensor ids, at::Tensor boxes, at::Tensor t_final,
                                           at::Tensor n_contrib, at::Tensor depth, std::optional<at::Tensor> g_image,
                                           std::optional<at::Tensor> g_alpha, std::optional<at::Tensor> g_depth,
                                           std::optional<at::Tensor> g_t_bg, int64_t W, int64_t H) {
  return composite_backward_impl<true>(means2d, conics, opac, feat, offsets, ids, boxes, t_final, n_contrib, depth,
                                       g_image, g_alpha, g_depth, g_t_bg, W, H);
}
// The colour gradient alone (fixed geometry: no mean, conic, opacity or depth gradients) ->
// [g_colors], the same bits as `composite_backward`'s.
std::vector<at::Tensor> composite_backward_features(
    at::Tensor means2d, at::Tensor conics, at::Tensor opac, at::Tensor feat, at::Tensor offsets, at::Tensor ids,
    at::Tensor boxes, at::Tensor t_final, at::Tensor n_contrib, at::Tensor depth, std::optional<at::Tensor> g_image,
    std::optional<at::Tensor> g_alpha, std::optional<at::Tensor> g_depth, std::optional<at::Tensor> g_t_bg,
    int64_t W, int64_t H) {
  return composite_backward_impl<false>(means2d, conics, opac, feat, offsets, ids, boxes, t_final, n_contrib, depth,
                                        g_image, g_alpha, g_depth, g_t_bg, W, H);
}

// [box rows of forward, of backward, forward calls, backward calls, lanes evaluated by forward, by
// backward] since the last call (a row is 16 pixel lanes against one Gaussian, a lane one pixel
// against one Gaussian); resets the counters.
at::Tensor stats() {
  auto out = at::empty({6}, at::kLong);
  auto* p = out.data_ptr<int64_t>();
  p[0] = g_rows_fwd.exchange(0);
  p[1] = g_rows_bwd.exchange(0);
  p[2] = g_calls_fwd.exchange(0);
  p[3] = g_calls_bwd.exchange(0);
  p[4] = g_lanes_fwd.exchange(0);
  p[5] = g_lanes_bwd.exchange(0);
  return out;
}

// CPU seconds the calling thread has run: the probes divide work by it, so a machine shared with
// other processes (threads waiting for a core) does not lower the measured per-core rate.
double thread_cpu_seconds() {
  timespec ts;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return double(ts.tv_sec) + 1e-9 * double(ts.tv_nsec);
}

// Whole-row float entries as two 8-lane windows (true) or one 16-lane vector (false): the same
// bits either way (tests/raster/test_ext_determinism.py); returns the previous setting.
bool set_row_windows(bool on) { return g_split_rows.exchange(on); }
bool row_windows() { return g_split_rows.load(); }

// Peak probe: `iters` rounds of 10 independent FMA chains on the vectors the rasteriser's float
// rows run on (16 floats with AVX-512, else the 8-float windows: 10 chains of 16 floats would not
// fit AVX2's 16 registers and would measure the stack, not the FMA units), on `threads` threads
// -> GFLOP per CPU second, i.e. per core (an FMA counts 2).
double fma_probe(int64_t iters, int64_t threads) {
  constexpr int NL = SPLIT_ROWS ? 8 : 16;
  typedef LanesN<float, NL>::V V;
  const int nt = int(std::max<int64_t>(1, threads));
  std::vector<float> sink(nt);
  std::vector<double> cpu(nt);
  run_threads(nt, [&](int t) {
    const double c0 = thread_cpu_seconds();
    V a0 = V{} + 1.0f, a1 = a0 + 0.1f, a2 = a0 + 0.2f, a3 = a0 + 0.3f, a4 = a0 + 0.4f, a5 = a0 + 0.5f,
      a6 = a0 + 0.6f, a7 = a0 + 0.7f, a8 = a0 + 0.8f, a9 = a0 + 0.9f;
    const V m = V{} + 0.999999f, c = V{} + 1e-7f;
    for (int64_t i = 0; i < iters; ++i) {
      a0 = a0 * m + c; a1 = a1 * m + c; a2 = a2 * m + c; a3 = a3 * m + c; a4 = a4 * m + c;
      a5 = a5 * m + c; a6 = a6 * m + c; a7 = a7 * m + c; a8 = a8 * m + c; a9 = a9 * m + c;
    }
    const V s = a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7 + a8 + a9;
    sink[t] = s[0] + s[NL - 1];
    cpu[t] = thread_cpu_seconds() - c0;
  });
  double sec = 0;
  for (double c : cpu) sec += c;
  volatile float keep = sink[0];
  (void)keep;
  return double(nt) * double(iters) * 10.0 * NL * 2.0 / sec / 1e9;
}

// Bandwidth probe: sum a float buffer of `n` elements `reps` times on `threads` threads (each its
// own contiguous part) -> GB/s read, wall clock (memory bandwidth is shared, not per core).
double read_probe(int64_t n, int64_t reps, int64_t threads) {
  const int nt = int(std::max<int64_t>(1, threads));
  std::unique_ptr<float[]> buf(new float[size_t(n)]);
  run_threads(nt, [&](int t) {  // first touch by the thread that reads it
    const int64_t lo = n * t / nt, hi = n * (t + 1) / nt;
    for (int64_t i = lo; i < hi; ++i) buf[i] = float(i & 7);
  });
  std::vector<double> sink(nt);
  const auto t0 = std::chrono::steady_clock::now();
  run_threads(nt, [&](int t) {
    typedef Lanes<float>::V V;
    const int64_t lo = (n * t / nt) & ~int64_t(15), hi = (n * (t + 1) / nt) & ~int64_t(15);
    V acc0{}, acc1{};
    for (int64_t r = 0; r < reps; ++r)
      for (int64_t i = lo; i + 32 <= hi; i += 32) {
        V x, y;
        std::memcpy(&x, buf.get() + i, sizeof(V));
        std::memcpy(&y, buf.get() + i + 16, sizeof(V));
        acc0 += x;
        acc1 += y;
      }
    sink[t] = double((acc0 + acc1)[0]);
  });
  const double sec = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  volatile double keep = sink[0];
  (void)keep;
  return double(n) * 4.0 * double(reps) / sec / 1e9;
}

// Front-to-back order of the visible Gaussians: the indices i with radii[i] > 0, stably sorted by
// depth (the same order as torch's stable argsort; NaN last, -0 equal to +0). An LSD radix sort on the float bits
// mapped to unsigned integers that compare as the floats do: a few linear passes instead of a
// comparison sort, 10x faster than nonzero + argsort + gather on 20k Gaussians.
template <typename T, typename U>
at::Tensor depth_order_impl(const at::Tensor& radii, const at::Tensor& depths) {
  const int64_t n = radii.size(0);
  const int32_t* r = radii.data_ptr<int32_t>();
  const T* d = depths.data_ptr<T>();
  constexpr int BITS = int(8 * sizeof(U));
  constexpr U SIGN = U(1) << (BITS - 1);
  std::vector<U> key, key2;
  std::vector<int64_t> idx, idx2;
  key.reserve(size_t(n));
  idx.reserve(size_t(n));
  for (int64_t i = 0; i < n; ++i) {
    if (r[i] <= 0) continue;
    U b;
    std::memcpy(&b, d + i, sizeof(U));
    if (std::isnan(d[i])) b = ~U(0);
    else if (d[i] == T(0)) b = SIGN;  // -0 and +0 are equal: index order decides, as in torch
    else b = (b & SIGN) ? U(~b) : U(b | SIGN);
    key.push_back(b);
    idx.push_back(i);
  }
  const size_t m = key.size();
  key2.resize(m);
  idx2.resize(m);
  for (int shift = 0; shift < BITS; shift += 8) {
    size_t count[257] = {0};
    for (size_t k = 0; k < m; ++k) ++count[((key[k] >> shift) & 255) + 1];
    bool one_bucket = false;
    for (int b = 1; b <= 256; ++b) one_bucket |= count[b] == m;
    if (one_bucket) continue;  // this digit is the same everywhere: the pass would not move anything
    for (int b = 1; b <= 256; ++b) count[b] += count[b - 1];
    for (size_t k = 0; k < m; ++k) {
      const size_t at = count[(key[k] >> shift) & 255]++;
      key2[at] = key[k];
      idx2[at] = idx[k];
    }
    key.swap(key2);
    idx.swap(idx2);
  }
  auto out = at::empty({int64_t(m)}, at::kLong);
  if (m) std::memcpy(out.data_ptr<int64_t>(), idx.data(), m * sizeof(int64_t));
  return out;
}

at::Tensor depth_order(at::Tensor radii, at::Tensor depths) {
  TORCH_CHECK(radii.dim() == 1 && radii.scalar_type() == at::kInt && radii.is_contiguous(),
              "depth_order: radii must be a contiguous int32 vector");
  TORCH_CHECK(depths.dim() == 1 && depths.size(0) == radii.size(0) && depths.is_contiguous(),
              "depth_order: depths must be a contiguous vector as long as radii");
  if (depths.scalar_type() == at::kFloat) return depth_order_impl<float, uint32_t>(radii, depths);
  TORCH_CHECK(depths.scalar_type() == at::kDouble, "depth_order: depths must be float32 or float64");
  return depth_order_impl<double, uint64_t>(radii, depths);
}

TORCH_LIBRARY(econsg_raster, m) {
  m.def("forward", &forward);
  m.def("bin", &bin);
  m.def("forward_binned", &forward_binned);
  m.def("backward", &backward);
  m.def("backward_features", &backward_features);
  m.def("forward_record", &forward_record);
  m.def("backward_record", &backward_record);
  m.def("replay_forward", &replay_forward);
  m.def("replay_backward", &replay_backward);
  m.def("composite_forward", &composite_forward);
  m.def("composite_backward", &composite_backward);
  m.def("composite_backward_features", &composite_backward_features);
  m.def("stats", &stats);
  m.def("depth_order", &depth_order);
  m.def("fma_probe", &fma_probe);
  m.def("set_row_windows", &set_row_windows);
  m.def("row_windows", &row_windows);
  m.def("read_probe", &read_probe);
}
