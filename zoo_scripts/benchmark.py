"""
The benchmark runner and analysis of :mod:`sb3_t4.experiments`, as a script (same arguments)::

    python zoo_scripts/benchmark.py run --preset quick --n-jobs 2
    python zoo_scripts/benchmark.py analyze --log-dir logs/benchmark --preset quick --out benchmarks/quick
    python zoo_scripts/benchmark.py list
"""

import sys

from sb3_t4.experiments.__main__ import main

if __name__ == "__main__":
    sys.exit(main())
