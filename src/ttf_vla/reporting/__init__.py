"""Reporting on kept episodes: per-cell statistics and paired tests (`cells`, `stats`), the robustness arms,
markdown tables and figures, and `ttf-vla report` (`report`). Reads what `evaluation` writes; runs nothing."""
