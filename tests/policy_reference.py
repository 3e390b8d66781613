"""The bound an exported (float32) policy is held to, against `PolicyGraph.in_float64`.

Why float64 and not torch's own float32 output: two float32 evaluations of the same graph differ by
their kernels' rounding, and the kernel torch picks on a CPU is not fixed from run to run (one CI run
saw torch's float32 output 3.5e-5 off float64 while ONNX Runtime's stayed 6.6e-6 off).
"""

#: float32 rounding through the policy MLPs, measured against float64 on 10,000 observations: 6.6e-6 (the
#: synthetic test agent), 3.1e-5 (the shipped A5 agent, larger weights); kernel paths were seen to differ
#: by x5. An error in the graph moves the output far more: divisors 1 % off give 0.19 and 0.86. On the
#: gain, 1e-3 is 0.1 % of K (K_eff = (1 + a) K).
FLOAT32_TOLERANCE = 1e-3
