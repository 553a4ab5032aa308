"""PT's human preference labels: format documentation (README.md) and `python -m human_labels.fetch`."""
