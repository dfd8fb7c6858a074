"""Tools on recorded data and on a running cell from outside: replay, export and import, identify,
analyze, monitor.
"""
