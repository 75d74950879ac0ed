"""Suite-wide settings: every stage runs in deterministic mode (fastunc.determinism), so that
straight runs, repeats and resumes compare bit for bit on any host load and thread count."""

import os

os.environ.setdefault("FASTUNC_DETERMINISTIC", "1")
