"""grid subpackage."""
