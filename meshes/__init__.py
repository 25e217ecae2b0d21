"""Object sets: generators, importer, normalisation, convex decomposition, catalog."""
