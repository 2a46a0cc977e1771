"""Real recorded data the library ships loaders for: the Plaza single-link ranging drives."""
