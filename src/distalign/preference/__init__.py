"""Chapter 5: preference datasets with policy labels, labelers and losses."""
