"""DV-VLN: dual-verified LLM navigation."""
__version__ = "0.1.0"
