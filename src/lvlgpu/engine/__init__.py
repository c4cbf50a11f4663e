"""Running whole jobs: one scan set (``run_scanset``), many (``batch``), streaming helpers."""
