"""Pure numerics of seed localisation: no threads, no I/O, no clock of its own.

Conventions: lengths in mm, angles in radians, quaternions scalar-first (w, x, y, z). A pose is
always marker -> tracker. The tip is in the marker frame, the seed in the tracker frame.
"""
