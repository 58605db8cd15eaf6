"""``mace demo``: every capability end to end on the embedded synthetic scene (``pipeline``), and the
report a person reads (``report``: Markdown + HTML, figures)."""
