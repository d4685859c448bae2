"""What each profile is for, in words: run descriptions in the MLflow UI and table headers.

Presentation only, kept out of `bench.recipe.config`: that module is part of the run cache's code
fingerprint, so rewording a description there would invalidate every run.
"""

from __future__ import annotations

PROFILE_DESCRIPTIONS: dict[str, str] = {
    "smoke": "seconds per model; for tests and CI",
    "quick": "Table 1 at reduced scale on a 2-core CPU (32 px, width 0.125, every 8th target, "
    "one thread per run): three seeds, each a 12-epoch budget (read from the certified reference "
    "runs where they are in the store)",
    "paper": "the paper's Sec. 4.1 settings (112x112, full width, Adam 1e-3, batch 32, 200 epochs)",
}
