"""Model tools: convert the authors' checkpoint (`convert`), build offline VLM directories (`offline_vlm`)."""
