// Shared by bench_planet and bench_dreamer: the rate of a repeated call, the pixel reacher,
// phase-1 episodes that fill an agent's buffer, and the pixel coders' share of Eigen's product
// rate.
#pragma once

#include <algorithm>
#include <array>
#include <chrono>
#include <cstdio>
#include <map>
#include <vector>

#include "loca.hpp"

namespace bench {
/// Calls of f per second over at least min_seconds, after one warm-up call.
template <class F>
double per_second(F&& f, double min_seconds = 1.0) {
  f();
  const auto t0 = std::chrono::steady_clock::now();
  int n = 0;
  double s = 0;
  do {
    f();
    ++n;
    s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  } while (s < min_seconds);
  return n / s;
}

/// ReacherLoCA with 64 x 64 x 3 pixel observations (the paper configurations').
struct Pixels : loca::ReacherDefaults {
  static constexpr loca::ReacherObservation observation = loca::ReacherObservation::pixels;
};

/// Drives `agent` through `episodes` whole phase-1 episodes of `env`.
template <class Agent, class Env>
void run_episodes(Agent& agent, Env& env, int episodes, loca::Rng& er, loca::Rng& ar) {
  for (int e = 0; e < episodes; ++e) {
    auto o = env.reset(loca::Start::phase1, er);
    agent.begin_episode(o, ar);
    for (int k = 0; k < Env::decisions_per_episode; ++k) {
      const auto a = agent.act(o, ar);
      auto r = env.step(a, er);
      agent.observe({o, a, r.reward, r.observation, false, r.truncated}, ar);
      o = r.observation;
    }
  }
}
}  // namespace bench

namespace bench {
/// One matrix product of the pixel coders: out (m x n) from inner dimension k.
struct Product {
  int m, k, n;
  enum Kind { plain, rhs_transposed, lhs_transposed } kind;  // A B, A B^T (accumulated), A^T B
};

/// The matrix products the tape issues for `model`'s image coders (its encoder's convolutions;
/// the decoder's linear layer and transposed convolutions, shapes read from its layers) on
/// `frames` frames, forward and backward, chunked as the tape chunks them (`limit`:
/// Tape::conv_scratch_limit). The encoder's input needs no gradient.
template <class Model>
std::vector<Product> coder_products(const Model& model, int frames, long limit) {
  constexpr int hz = Model::H + Model::Z;
  static_assert(Model::E == Model::flat, "coder_products: an encoder with a linear layer is not counted");
  std::vector<Product> out;
  const auto chunks = [&](long per_frame, auto add) {
    const long step = std::max(1L, limit / per_frame);
    for (long b0 = 0; b0 < frames; b0 += step) add(static_cast<int>(std::min<long>(step, frames - b0)));
  };
  bool first = true;
  for (const auto& layer : model.encoder_convolutions()) {
    const loca::nn::Conv2dShape& s = layer.shape();
    const int o = s.out_channels, r = s.in_channels * s.kernel * s.kernel;
    const int p = loca::nn::conv2d_output_size(s.height, s.kernel, s.stride, s.padding) *
                  loca::nn::conv2d_output_size(s.width, s.kernel, s.stride, s.padding);
    chunks(long(r) * p, [&](int c) {
      out.push_back({o, r, c * p, Product::plain});                          // W cols
      out.push_back({o, c * p, r, Product::rhs_transposed});                 // dW += G cols^T
      if (!first) out.push_back({r, o, c * p, Product::lhs_transposed});     // W^T G, then col2im
    });
    first = false;
  }
  out.push_back({Model::flat, hz, frames, Product::plain});  // the decoder's linear layer
  out.push_back({Model::flat, frames, hz, Product::rhs_transposed});
  out.push_back({hz, Model::flat, frames, Product::lhs_transposed});
  for (const auto& layer : model.decoder_convolutions()) {
    const loca::nn::Conv2dShape& s = layer.shape();
    const int r = s.out_channels * s.kernel * s.kernel, p = s.height * s.width, channels = s.in_channels;
    chunks(long(r) * p, [&](int c) {
      out.push_back({r, channels, c * p, Product::lhs_transposed});  // W^T x, then col2im
      out.push_back({channels, c * p, r, Product::rhs_transposed});  // dW += x cols^T
      out.push_back({channels, r, c * p, Product::plain});           // W cols (im2col of G)
    });
  }
  return out;
}

/// Prints the pixel coders' rate on the tape (an Rssm's encode and decode of `frames` frames,
/// forward and backward) beside Eigen's for exactly their matrix products, and returns the
/// coders' seconds per call.
template <class Model>
double print_coder_share(const char* name, Model& model, int frames, double min_seconds) {
  using M = Eigen::MatrixXf;
  loca::nn::Tape<float> tape;
  const M x = M::Random(Model::inputs, frames).cwiseAbs(), hz = M::Random(Model::H + Model::Z, frames);
  const double calls = per_second([&] {
    tape.clear();
    const auto e = model.encode(tape, tape.constant(x));
    const auto y = model.decode(tape, tape.input(hz));
    model.parameters().zero_grad();
    tape.backward(tape.add(tape.sum(tape.square(e)), tape.sum(tape.square(y))));
  }, min_seconds);
  const auto products = coder_products(model, frames, static_cast<long>(tape.conv_scratch_limit()));
  // One set of operands per distinct shape (a layer's chunks share theirs, as the tape's buffers
  // do): memory stays that of a chunk, not of the whole batch.
  std::map<std::array<int, 4>, std::array<M, 3>> operands;
  double flops = 0;
  for (const Product& p : products) {
    flops += 2.0 * p.m * p.k * p.n;
    auto& o = operands[{p.m, p.k, p.n, static_cast<int>(p.kind)}];
    if (o[2].size() > 0) continue;
    o[0] = p.kind == Product::lhs_transposed ? M::Random(p.k, p.m) : M::Random(p.m, p.k);
    o[1] = p.kind == Product::rhs_transposed ? M::Random(p.n, p.k) : M::Random(p.k, p.n);
    o[2] = M::Zero(p.m, p.n);
  }
  const double eigen_calls = per_second([&] {
    for (const Product& p : products) {
      auto& [a, b, c] = operands[{p.m, p.k, p.n, static_cast<int>(p.kind)}];
      switch (p.kind) {
        case Product::plain: c.noalias() = a * b; break;
        case Product::rhs_transposed: c.noalias() += a * b.transpose(); break;
        case Product::lhs_transposed: c.noalias() = a.transpose() * b; break;
      }
    }
  }, min_seconds);
  std::printf("pixel coders, %s (depth %d, %d frames, forward and backward): %.1f GFLOP/s (%.2f GFLOP per call)\n", name,
              Model::flat / 32, frames, flops * calls / 1e9, flops / 1e9);
  std::printf("Eigen's product rate at the same shapes, pixel coders, %s: %.1f GFLOP/s\n", name, flops * eigen_calls / 1e9);
  std::printf("pixel coders, %s: %.0f %% of Eigen's product rate\n", name, 100.0 * calls / eigen_calls);
  return 1.0 / calls;
}
}  // namespace bench
