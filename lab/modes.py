"""The modes the demo flies, as plain names (no imports: the CLI reads them to build its help)."""

from __future__ import annotations

__all__ = ["DEMO_MODES", "ROBUST_DEMO_MODES"]

#: The modes the demo can fly, in the order it flies them.
DEMO_MODES = ("none", "cdob", "cdob-paper", "hte", "indi", "idob", "idob-scheduled", "idob-causal",
              "idob-misclassified")
#: Image-based demo modes flying the robust feed-forward (the others fly their plan on schedule).
ROBUST_DEMO_MODES = ("idob", "idob-misclassified")
