"""Vision-aided precise positioning with motion-based local calibration (P-V, docs/methods.md §7)."""
