// One safe control step from C++, without Python: an `abnet export --format aoti` package
// run by libtorch's AOTInductor loader.
//
//   abnet export --checkpoint runs/ab10 --format aoti --out ab10-aoti.pt2
//   python examples/build_policy_step.py            # g++ against the installed torch
//   ./examples/policy_step ab10-aoti.pt2 30 14 0 2 -- 5
//
// Arguments: the package, the state's n numbers, "--", the goal's g numbers (raw units). The
// package's metadata gives the dtype it was exported with. It runs the step 2,000 times at
// batch 1 and prints the control u, the feasibility flag and the latency percentiles of a call.

#include <torch/csrc/inductor/aoti_package/model_package_loader.h>
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

int main(int argc, char** argv) {
  if (argc < 4) {
    std::fprintf(stderr, "usage: %s PACKAGE STATE... -- GOAL...\n", argv[0]);
    return 2;
  }
  std::vector<double> state, goal;
  bool in_goal = false;
  for (int i = 2; i < argc; ++i) {
    if (std::string(argv[i]) == "--") {
      in_goal = true;
      continue;
    }
    (in_goal ? goal : state).push_back(std::strtod(argv[i], nullptr));
  }
  if (state.empty() || goal.empty()) {
    std::fprintf(stderr, "give the state's numbers, then --, then the goal's\n");
    return 2;
  }
  torch::set_num_threads(1);
  torch::inductor::AOTIModelPackageLoader policy(argv[1]);
  const auto meta = policy.get_metadata();
  const auto found = meta.find("abnet.dtype");
  if (found == meta.end() || (found->second != "float64" && found->second != "float32")) {
    std::fprintf(stderr, "%s has no abnet.dtype metadata: not written by abnet export\n",
                 argv[1]);
    return 2;
  }
  const auto dtype = found->second == "float64" ? torch::kFloat64 : torch::kFloat32;
  if (std::to_string(state.size()) != meta.at("abnet.state_dim") ||
      std::to_string(goal.size()) != meta.at("abnet.goal_dim")) {
    std::fprintf(stderr, "this policy takes %s state and %s goal numbers\n",
                 meta.at("abnet.state_dim").c_str(), meta.at("abnet.goal_dim").c_str());
    return 2;
  }
  const auto as_row = [dtype](const std::vector<double>& values) {
    return torch::tensor(values, torch::kFloat64).to(dtype).reshape({1, -1});
  };
  const std::vector<torch::Tensor> inputs = {as_row(state), as_row(goal)};
  std::vector<torch::Tensor> outputs = policy.run(inputs);  // u (1, q), feasible (1,)
  const int calls = 2000;
  std::vector<double> micros(calls);
  for (int i = 0; i < calls; ++i) {
    const auto start = std::chrono::steady_clock::now();
    outputs = policy.run(inputs);
    const auto stop = std::chrono::steady_clock::now();
    micros[i] = std::chrono::duration<double, std::micro>(stop - start).count();
  }
  std::sort(micros.begin(), micros.end());
  const torch::Tensor u = outputs[0].to(torch::kFloat64).reshape({-1});
  std::printf("u");
  for (int64_t j = 0; j < u.size(0); ++j) {
    std::printf(" %.17g", u[j].item<double>());
  }
  std::printf("\nfeasible %d\n", outputs[1].item<bool>() ? 1 : 0);
  std::printf("latency over %d calls: p50 %.1f us | p90 %.1f us | p99 %.1f us\n", calls,
              micros[calls / 2], micros[calls * 9 / 10], micros[calls * 99 / 100]);
  return 0;
}
