"""What runs write for other tools: the benchmark result file, hloc, kapture and the HTML report."""
