"""One module per capture format, each with ``read(root, options) -> Capture`` and a writer."""
