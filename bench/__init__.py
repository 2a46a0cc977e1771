"""Benchmarks that reproduce the paper and measure speed; run each as a module from the repo root.
Results are written only with ``--write`` (else printed); ``--help`` lists a bench's options.

python -m bench.factors --write    # our factors vs GTSAM's C++ factors -> bench/results/factors.md
python -m bench.table1 --write     # Table 1, anchor detection          -> bench/results/table1.md
python -m bench.anchor_integrity --write  # misleading anchors -> bench/results/anchor_integrity.md
python -m bench.integrity --write  # PLs, ellipses, alarms, faults -> bench/results/integrity.md
python -m bench.fig10 --write      # Fig. 10, two-station fusion        -> bench/results/fig10.md
python -m bench.plaza --write      # Plaza1/2 single-link vs all-beacon -> bench/results/plaza.md
python -m bench.vo --write         # stereo VO vs an OpenCV baseline    -> bench/results/vo.md
python -m bench.service --write    # the REST service under fleet load  -> bench/results/service.md
"""
