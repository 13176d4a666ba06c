"""Reports: Markdown with matplotlib figures like the paper's, from evaluated runs and calibrations."""
