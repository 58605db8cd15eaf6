"""Benchmarks (``mace bench ...``): each writes JSON and a Markdown table; ratios measured in one run."""

# The localization table's rows (Poker comes with MACE: it runs the MACE map's experts). Here, not in
# bench.localization, so the CLI can list them without importing torch.
LOCALIZATION_VARIANTS = ("ACE", "MACE", "MACE w/o ALF-LB", "MACE w/o decoder")
