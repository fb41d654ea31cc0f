"""Test helpers: synthetic lean-image datasets (:mod:`helpers.datasets`) and AOI bundles (:mod:`helpers.bundles`)."""
