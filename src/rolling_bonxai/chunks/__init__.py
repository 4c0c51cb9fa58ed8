"""chunks subpackage."""
