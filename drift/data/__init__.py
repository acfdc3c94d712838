"""Scene model, scene cache and sources. Knows nothing of models or training."""
