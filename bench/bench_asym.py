"""Print the benchmark table for the current card, append it to bench/out/results.csv, plot time vs frames.

    python bench/bench_asym.py --backends triton cuda            # GPU: the issue-3/4 table
    python bench/bench_asym.py                                   # CPU: a small version (reference)

Same as ``python -m spark3r_kernels bench``; see spark3r_kernels/bench_suite.py for the options.
"""

import sys

from spark3r_kernels.bench_suite import main

if __name__ == "__main__":
    sys.exit(main())
