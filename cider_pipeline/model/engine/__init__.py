"""The inference engine of the CIDER network: how a forward without gradients runs on the CPU."""
