# Drop the points far from the cloud's median (rfmpose.inference.filters.RadialTrim; docs/data.md has
# its options, e.g. +cloud_filter.factor=2.0).
name: trim
