"""Host infrastructure: settings and request security."""
