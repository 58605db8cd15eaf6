"""Benchmarks (``mace bench ...``): each writes JSON and a Markdown table; ratios measured in one run."""
