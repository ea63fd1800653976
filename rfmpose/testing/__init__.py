"""Testing helpers for rfmpose and its plugins: contract checks, fixtures, tiny data."""
