"""What runs write for other tools: hloc's descriptors and pairs, kapture, the HTML report."""
