"""Processing provider "stripcal": the pipeline's commands as Processing algorithms."""
