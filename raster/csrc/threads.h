// Plain std::thread helpers shared by the CPU kernels of raster/csrc.
//
// Not OpenMP: idle OpenMP workers spin, and on a machine shared by many processes the spinning
// starves the thread that still has work (measured 10x slower than passive waiting).
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <thread>
#include <vector>

namespace econsg {

// Runs worker(thread_index) on nt threads (the caller is thread 0) and joins them.
template <typename F>
void run_threads(int nt, F&& worker) {
  std::vector<std::thread> pool;
  for (int t = 1; t < nt; ++t) pool.emplace_back(worker, t);
  worker(0);
  for (auto& th : pool) th.join();
}

// body(lo, hi) over [0, n) split in contiguous chunks, one per thread (torch.get_num_threads(),
// at most 8); inputs smaller than min_per_thread stay on the calling thread. Below the default a
// second std::thread (started per call) costs about what it saves: with both cores free a
// demo-size projection or SH call (40k Gaussians) is faster on two, with the other core busy
// slightly slower than on one (README, "Where a training step goes").
template <typename F>
void parallel_chunks(int64_t n, F&& body, int64_t min_per_thread = 8192) {
  const int64_t by_size = std::max<int64_t>(1, n / std::max<int64_t>(1, min_per_thread));
  const int nt = int(std::min<int64_t>({int64_t(std::max(1, at::get_num_threads())), int64_t(8), by_size}));
  if (nt <= 1) {
    body(int64_t(0), n);
    return;
  }
  const int64_t step = (n + nt - 1) / nt;
  run_threads(nt, [&](int t) {
    const int64_t lo = std::min(n, t * step), hi = std::min(n, (t + 1) * step);
    if (lo < hi) body(lo, hi);
  });
}

}  // namespace econsg
