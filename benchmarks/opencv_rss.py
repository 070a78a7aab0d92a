"""Memory of a process that imports cv2 and detects one ArUco marker (the OpenCV wheel's cost in RSS).

    .venv/bin/python -m benchmarks.opencv_rss

Renders a 4×4 marker into a 640×480 image, detects it, and prints VmRSS with its anonymous and file-backed
parts from /proc/self/status. The file-backed part depends on what the page cache holds of cv2's shared
library, so compare two wheels side by side on the same machine. The figures are in docs/decisions.md.
"""

from __future__ import annotations

import cv2
import numpy as np

from testkit.procstat import memory_mib


def main() -> int:
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    img = np.full((480, 640), 255, np.uint8)
    img[100:300, 200:400] = cv2.aruco.generateImageMarker(d, 7, 200)
    _corners, ids, _rejected = cv2.aruco.ArucoDetector(d, cv2.aruco.DetectorParameters()).detectMarkers(img)
    if ids is None or ids.ravel().tolist() != [7]:
        raise SystemExit(f"marker 7 not detected (ids {ids})")
    mib = memory_mib()
    print(
        f"cv2 {cv2.__version__}: VmRSS {mib['VmRSS']:.1f} MiB "
        f"(anonymous {mib['RssAnon']:.1f}, file-backed {mib['RssFile']:.1f})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
