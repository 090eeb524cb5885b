"""Reference evaluator: matchers -> relative poses -> metric scale -> per-pair results -> report."""
