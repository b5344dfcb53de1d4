"""pitorch benchmarks: ``python -m benchmarks`` measures everything side by side in one run and prints ratios.

Absolute times on shared machines are noise; ratios measured in the same run, interleaved, are not. Sections:

1. :mod:`benchmarks.linalg` — the batched closed-form PI (forward, forward + backward) against a loop over
   ``scipy.linalg.solve_discrete_lyapunov``; the cost of the stability check and of validation; doubling vs
   Kronecker; torch threads 1 vs 2.
2. :mod:`benchmarks.loops` — the linear training loop (``train.loop.Loop`` on the ``stationary`` experiment) in
   env-steps/s against the bare simulation and a NumPy/SciPy implementation of the same mathematics;
   :mod:`benchmarks.rule_timing` — one controller update and its parts, against the same step in NumPy.
3. :mod:`benchmarks.tanh` — the tanh loop with TiPI on ChainWorld (and MuJoCo Swimmer-v5 when available): the
   overhead of control and learning beside the world's own step.
4. :mod:`benchmarks.growth` — time per call against n and B (per-call overhead vs O(B n³)), table and figure.
5. :mod:`benchmarks.candidates` — prototypes of library fixes, measured beside the code they would replace.
6. :mod:`benchmarks.body` — one MuJoCo body against its bare simulator and a plain NumPy TiPI loop (table 3c).
7. :mod:`benchmarks.population` — P members as one batched program against P single runs (table 3b).
8. :mod:`benchmarks.bodies` — TiPI populations of MuJoCo bodies against the raw physics of the same bodies
   (plain ``mj_step``, pitorch's physics on 1 and all threads, ``mujoco.rollout``), with a figure (table 3d).

``python -m benchmarks --help`` lists the options; ``--quick`` is a short run, ``--tiny`` a smoke run.
"""
