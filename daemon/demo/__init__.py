"""``ftbridge demo``, ``ftbridge sim`` and ``ftbridge bench``: the virtual cell as a process, the
paper's experiment on it, the benchmarks' runner.
"""
