// loca::nn benchmarks, one thread. Output: one line per figure, "<figure>: <number> <unit>".
//   - forward + backward + Adam updates/s of the 4x64 tanh MLP (2 inputs, 3 outputs) at batch 32,
//     float and double, through the static Mlp and, for comparison, through the tape;
//   - the environment steps/s of nonlinear Dyna Q estimated by timing its exact mix of network
//     calls per environment step on synthetic data (SPEC Section 3, Algorithm 2): one batch-1
//     forward of the Q network to act; 5 model-learning steps (forward + backward + Adam of the
//     dynamics, reward and termination networks on mini-batches of 32 drawn from a buffer);
//     5 planning steps (forward of the three model networks and of the target Q network on 32
//     states, forward + backward + Adam of the Q network); a target copy every 500 steps;
//   - heap allocations per Dyna Q step and per tape update after warm-up (glibc only: malloc
//     is counted);
//   - images/s through a DreamerV2-sized convolution and transposed convolution on the tape.
// Built by CMake as build/bench/bench_nn (optimised, -march=native with LOCA_NATIVE).
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <utility>
#include <vector>

#include "loca.hpp"

#if defined(__GLIBC__)
// Counts every heap allocation (Eigen's aligned_malloc and operator new both end in malloc).
extern "C" void* __libc_malloc(std::size_t);
namespace {
unsigned long long malloc_calls = 0;
}
extern "C" void* malloc(std::size_t n) {
  ++malloc_calls;
  return __libc_malloc(n);
}
#define LOCA_BENCH_COUNTS_MALLOC 1
#endif

namespace {
namespace nn = loca::nn;

/// Best rate over `reps` timings of `iters` calls of f (calls per second).
template <class F>
double rate(F&& f, int iters, int reps = 3) {
  for (int i = 0; i < iters / 10 + 1; ++i) f();  // warm up
  double best = 0.0;
  for (int r = 0; r < reps; ++r) {
    const auto t0 = std::chrono::steady_clock::now();
    for (int i = 0; i < iters; ++i) f();
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    best = std::max(best, iters / s);
  }
  return best;
}

template <class S>
double mlp_updates_per_second() {
  using Net = nn::Mlp4x64Tanh<2, 3, S>;
  loca::Rng rng(1);
  Net net(rng);
  typename Net::Workspace ws;
  nn::Adam<S> adam(net, nn::AdamParams{.lr = 1e-4});
  Eigen::Matrix<S, 2, Eigen::Dynamic> x(2, 32);
  Eigen::Matrix<S, 3, Eigen::Dynamic> t(3, 32), g;
  for (Eigen::Index i = 0; i < x.size(); ++i) x.data()[i] = static_cast<S>(rng.uniform(-1, 1));
  for (Eigen::Index i = 0; i < t.size(); ++i) t.data()[i] = static_cast<S>(rng.uniform(-1, 1));
  return rate([&] {
    nn::squared_error(net.forward(x, ws), t, g);
    net.backward(ws, g);
    adam.step(net);
  }, 20000);
}

double mlp_forwards_per_second() {
  using Net = nn::Mlp4x64Tanh<2, 3, float>;
  loca::Rng rng(1);
  Net net(rng);
  Net::Workspace ws;
  Eigen::Matrix<float, 2, Eigen::Dynamic> x = Eigen::MatrixXf::Random(2, 32);
  float sink = 0;
  const double r = rate([&] { sink += net.forward(x, ws)(0, 0); }, 50000);
  return sink == 12345.f ? 0.0 : r;
}

/// Updates/s through the tape, and heap allocations per update after warm-up (-1 if unknown).
std::pair<double, double> tape_updates_per_second() {
  loca::Rng rng(1);
  nn::Parameters<float> store;
  const nn::DenseStack<float> mlp(store, "q", {2, 64, 64, 64, 64, 3}, nn::ActivationKind::tanh, rng);
  nn::Adam<float> adam(store, nn::AdamParams{.lr = 1e-4});
  nn::Tape<float> tape;
  const Eigen::MatrixXf x = Eigen::MatrixXf::Random(2, 32), t = Eigen::MatrixXf::Random(3, 32);
  auto update = [&] {
    tape.clear();
    const auto y = mlp(tape, store, tape.constant(x));
    const auto loss = tape.sum(tape.squared_error(y, tape.constant(t)));
    store.zero_grad();
    tape.backward(loss);
    adam.step(store);
  };
  const double r = rate(update, 10000);
  double allocations = -1;
#ifdef LOCA_BENCH_COUNTS_MALLOC
  const unsigned long long before = malloc_calls;
  for (int i = 0; i < 1000; ++i) update();
  allocations = static_cast<double>(malloc_calls - before) / 1000.0;
#endif
  return {r, allocations};
}

/// Images/s through one convolution layer on the tape, forward + backward (float, batch 50).
double conv_images_per_second(bool transposed) {
  loca::Rng rng(1);
  nn::Parameters<float> store;
  const nn::Conv2dShape enc{.in_channels = 3, .out_channels = 32, .height = 64, .width = 64, .kernel = 4, .stride = 2};
  const nn::Conv2dShape dec{.in_channels = 64, .out_channels = 32, .height = 14, .width = 14, .kernel = 6, .stride = 2};
  const nn::Conv2d<float> conv(store, "enc", enc, rng);
  const nn::ConvTranspose2d<float> deconv(store, "dec", dec, rng);
  const int batch = 50;
  const Eigen::MatrixXf x = Eigen::MatrixXf::Random(transposed ? 64 * 14 * 14 : 3 * 64 * 64, batch);
  nn::Tape<float> tape;
  const double updates = rate([&] {
    tape.clear();
    const auto y = transposed ? deconv(tape, store, tape.constant(x)) : conv(tape, store, tape.constant(x));
    store.zero_grad();
    tape.backward(tape.sum(tape.square(y)));
  }, 20, 2);
  return updates * batch;
}

// The nonlinear Dyna Q pass mix on synthetic data.
class DynaMix {
 public:
  using Dyn = nn::Mlp4x64Tanh<2, 6>;  // 3 actions x 2 state dimensions
  using Head = nn::Mlp4x64Tanh<2, 3>;  // reward, termination logits, action values: one per action
  static constexpr int batch = 32, actions = 3, buffer = 100000;

  DynaMix() : rng_(7), dyn_(rng_), rew_(rng_), term_(rng_), q_(rng_), q_target_(q_) {
    const nn::AdamParams model{.lr = 5e-5}, value{.lr = 5e-6};
    adam_dyn_ = nn::Adam<float>(dyn_, model);
    adam_rew_ = nn::Adam<float>(rew_, model);
    adam_term_ = nn::Adam<float>(term_, model);
    adam_q_ = nn::Adam<float>(q_, value);
    states_.resize(2, buffer);
    next_.resize(2, buffer);
    for (Eigen::Index i = 0; i < states_.size(); ++i) {
      states_.data()[i] = static_cast<float>(rng_.uniform(-1, 1));
      next_.data()[i] = static_cast<float>(rng_.uniform(-1, 1));
    }
    buf_actions_.resize(buffer);
    rewards_.resize(buffer);
    terminal_.resize(buffer);
    for (int i = 0; i < buffer; ++i) {
      buf_actions_[static_cast<std::size_t>(i)] = rng_.integer(actions);
      rewards_[static_cast<std::size_t>(i)] = rng_.bernoulli(0.01) ? 1.0f : 0.0f;
      terminal_[static_cast<std::size_t>(i)] = rewards_[static_cast<std::size_t>(i)];
    }
    x_.resize(2, batch);
    x1_.resize(2, 1);
    target_next_.resize(2, batch);
    target_r_.resize(1, batch);
    target_z_.resize(1, batch);
    mask_.resize(1, batch);
    y_.resize(1, batch);
    a_.resize(batch);
  }

  void env_step() {
    // act: epsilon-greedy on q(s, .) with a batch-1 forward
    x1_ = states_.col(rng_.integer(buffer));
    const auto& q1 = q_.forward(x1_, ws_act_);
    Eigen::Index best = 0;
    q1.col(0).maxCoeff(&best);
    sink_ += static_cast<float>(best);
    // 5 model-learning steps
    for (int m = 0; m < 5; ++m) {
      for (int j = 0; j < batch; ++j) {
        const int i = rng_.integer(buffer);
        x_.col(j) = states_.col(i);
        target_next_.col(j) = next_.col(i);
        target_r_(0, j) = rewards_[static_cast<std::size_t>(i)];
        target_z_(0, j) = terminal_[static_cast<std::size_t>(i)];
        mask_(0, j) = (1.0f - terminal_[static_cast<std::size_t>(i)]) / batch;
        a_[static_cast<std::size_t>(j)] = buf_actions_[static_cast<std::size_t>(i)];
      }
      nn::gather_heads(dyn_.forward(x_, ws_dyn_), a_, 2, head2_);
      nn::squared_error(head2_, target_next_, mask_, ghead2_);
      nn::scatter_heads(ghead2_, a_, actions, gdyn_);
      dyn_.backward(ws_dyn_, gdyn_);
      adam_dyn_.step(dyn_);

      nn::gather_heads(rew_.forward(x_, ws_rew_), a_, 1, head1_);
      nn::squared_error(head1_, target_r_, ghead1_);
      nn::scatter_heads(ghead1_, a_, actions, ghead3_);
      rew_.backward(ws_rew_, ghead3_);
      adam_rew_.step(rew_);

      nn::gather_heads(term_.forward(x_, ws_term_), a_, 1, head1_);
      nn::bce_with_logits(head1_, target_z_, ghead1_);
      nn::scatter_heads(ghead1_, a_, actions, ghead3_);
      term_.backward(ws_term_, ghead3_);
      adam_term_.step(term_);
    }
    // 5 planning steps
    for (int p = 0; p < 5; ++p) {
      for (int j = 0; j < batch; ++j) {
        x_.col(j) = states_.col(rng_.integer(buffer));
        a_[static_cast<std::size_t>(j)] = rng_.integer(actions);
      }
      nn::gather_heads(dyn_.forward(x_, ws_plan_dyn_), a_, 2, head2_);
      nn::gather_heads(rew_.forward(x_, ws_plan_rew_), a_, 1, r_hat_);
      nn::gather_heads(term_.forward(x_, ws_plan_term_), a_, 1, z_hat_);
      const auto& q_next = q_target_.forward(head2_, ws_target_);
      for (int j = 0; j < batch; ++j) {
        const float done = 1.0f / (1.0f + std::exp(-z_hat_(0, j)));
        y_(0, j) = r_hat_(0, j) + 0.99f * (1.0f - done) * q_next.col(j).maxCoeff();
      }
      nn::gather_heads(q_.forward(x_, ws_q_), a_, 1, head1_);
      nn::squared_error(head1_, y_, ghead1_);
      nn::scatter_heads(ghead1_, a_, actions, ghead3_);
      q_.backward(ws_q_, ghead3_);
      adam_q_.step(q_);
    }
    if (++steps_ % 500 == 0) nn::copy_parameters(q_, q_target_);
  }
  float sink() const { return sink_ + q_.parameters()[0]; }

 private:
  loca::Rng rng_;
  Dyn dyn_;
  Head rew_, term_, q_, q_target_;
  nn::Adam<float> adam_dyn_, adam_rew_, adam_term_, adam_q_;
  Dyn::Workspace ws_dyn_, ws_plan_dyn_;
  Head::Workspace ws_rew_, ws_term_, ws_q_, ws_target_, ws_act_, ws_plan_rew_, ws_plan_term_;
  Eigen::Matrix<float, 2, Eigen::Dynamic> states_, next_, x_, x1_, target_next_, head2_, ghead2_;
  Eigen::Matrix<float, 1, Eigen::Dynamic> target_r_, target_z_, mask_, y_, head1_, ghead1_, r_hat_, z_hat_;
  Eigen::Matrix<float, 3, Eigen::Dynamic> ghead3_;
  Eigen::Matrix<float, 6, Eigen::Dynamic> gdyn_;
  std::vector<int> buf_actions_, a_;
  std::vector<float> rewards_, terminal_;
  long long steps_ = 0;
  float sink_ = 0;
};
}  // namespace

int main(int argc, char** argv) {
  const bool dyna_only = argc > 1 && std::string(argv[1]) == "dyna";  // for profiling
  if (!dyna_only) {
  std::printf("mlp 4x64 tanh forward+backward+adam updates/s (batch 32): %.0f updates/s\n", mlp_updates_per_second<float>());
  std::printf("mlp 4x64 tanh forward+backward+adam updates/s (batch 32, double): %.0f updates/s\n",
              mlp_updates_per_second<double>());
  std::printf("mlp 4x64 tanh forward passes/s (batch 32): %.0f passes/s\n", mlp_forwards_per_second());
  const auto [tape_rate, tape_allocations] = tape_updates_per_second();
  std::printf("tape mlp 4x64 tanh forward+backward+adam updates/s (batch 32): %.0f updates/s\n", tape_rate);
  if (tape_allocations >= 0)
    std::printf("heap allocations per tape mlp update after warm-up: %.3f allocations\n", tape_allocations);
  std::printf("tape conv2d 3->32 k4 s2 64x64 forward+backward (batch 50): %.0f images/s\n", conv_images_per_second(false));
  std::printf("tape conv_transpose2d 64->32 k6 s2 14x14->32x32 forward+backward (batch 50): %.0f images/s\n",
              conv_images_per_second(true));
  }

  DynaMix dyna;
  const double steps = rate([&] { dyna.env_step(); }, 3000);
  std::printf("nonlinear dyna q env steps/s (estimated from the pass mix above): %.0f steps/s\n", steps);
#ifdef LOCA_BENCH_COUNTS_MALLOC
  const unsigned long long before = malloc_calls;
  for (int i = 0; i < 1000; ++i) dyna.env_step();
  std::printf("heap allocations per nonlinear dyna q env step after warm-up: %.3f allocations\n",
              static_cast<double>(malloc_calls - before) / 1000.0);
#endif
  return dyna.sink() == 12345.f ? 1 : 0;
}
