"""Data: episodes, shards, windows, action codec and the DemoDataModule."""
