"""Support code shared by the tests and the benchmarks, never imported by seedloc itself.

- acquisition: synthetic probe-over-marker acquisitions with known truth (the honesty tests and benchmark)
- fuzz: the parser fuzz targets and their runner (tests/unit/test_fuzz.py, benchmarks/fuzz.py)
- config: the one writer of daemon config files for tests and benchmarks

Both import it with the repository root on sys.path (pytest's pythonpath, `python -m benchmarks.x`).
"""
