"""Test helpers, imported as ``from helpers.X import ...`` (pytest puts tests/ on the path): synthetic lean-image
datasets (:mod:`helpers.datasets`), AOI bundles (:mod:`helpers.bundles`, with the Berlin test centre), the CLI
(:mod:`helpers.cli`), fuzzing (:mod:`helpers.fuzzing`) and process aids (:mod:`helpers.processes`)."""
