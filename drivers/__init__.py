"""Hardware and its emulators, one sub-package a device family; `scene` is the emulated world."""
