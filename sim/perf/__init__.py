"""Micro-benchmarks behind `holocart perf`: codecs and buses, the plant step."""
