"""Test helpers, imported as ``from helpers.X import ...`` only (pytest puts tests/ on the path; a second spelling,
``tests.helpers.X``, would load every helper and its caches twice): synthetic lean-image datasets
(:mod:`helpers.datasets`), AOI bundles (:mod:`helpers.bundles`, with the Berlin test centre), the CLI
(:mod:`helpers.cli`), the shell commands of a doc page (:mod:`helpers.docs`), fuzzing (:mod:`helpers.fuzzing`),
process aids (:mod:`helpers.processes`) and the tiny trained pipeline (:mod:`helpers.pipeline`)."""
