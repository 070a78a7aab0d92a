"""Support code shared by the tests and the benchmarks, never imported by seedloc itself.

- acquisition: synthetic probe-over-marker acquisitions with known truth (the honesty tests and benchmark)
- fuzz: the parser fuzz targets and their runner (tests/unit/test_fuzz.py, benchmarks/fuzz.py)
- config: the one writer of daemon config files for tests and benchmarks
- baselines: the plain solver and the correlated-error bound the honesty benchmark compares against
- processes: `seedloc run`, `seedloc ui` and the NDI emulator as processes; a loopback zenoh peer
- messages: seed and status messages as the daemon publishes them
- browser: headless Chromium and a page that fails on a script error (the page's tests and benchmarks)
- navigation, replay: a scene's pointer navigated, a LiveFilter fed in time order (a benchmark and its tests)
- streaming, figures: a driver read for a while; percentiles as the benchmarks print them
- procstat, soak: a process's CPU and RSS; the fault campaign
- devices: distances read from an open probe, a probe+emu:// device's backend, a reader's outage events

Both import it with the repository root on sys.path (pytest's pythonpath, `python -m benchmarks.x`).
"""
