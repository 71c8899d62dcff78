"""dashpose's learned feature extractor: a SuperPoint-style CNN trained on CPU by this package."""
