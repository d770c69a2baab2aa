"""One module per CLI/pipeline command; each has NAME, HELP, add_arguments, run, summary."""
