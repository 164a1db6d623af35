"""Throughput study (issue 7, section 1): Flash vs numpy, FAISS and a dense matmul.

A thin wrapper around :func:`flash_jax.bench.main`; see that module for the
workloads, what each peer computes, the measures and the outputs.

    python experiments/throughput.py --quick     # ~1 minute
    python experiments/throughput.py             # default grid, < 10 minutes on 2 cores
    python experiments/throughput.py --full      # adds N = 5.8e6, streamed in blocks
"""

import sys

from flash_jax.bench import main

if __name__ == "__main__":
    sys.exit(main())
