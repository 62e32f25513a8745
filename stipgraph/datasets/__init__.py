"""Dataset readers turning each dataset's own files into common `Video` records."""
