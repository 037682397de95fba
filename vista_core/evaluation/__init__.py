"""The paper's evaluation (§IV-B): pair relevance and correctness, precision/recall over S_max, map accuracy."""
