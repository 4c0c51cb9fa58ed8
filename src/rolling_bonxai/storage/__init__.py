"""storage subpackage."""
