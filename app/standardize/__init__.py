"""The ISR-standardized copy: selectors, the copy itself, its background worker, offline resample, the report."""
