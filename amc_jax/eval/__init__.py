"""Evaluation: inference policy (RTC), steering / latent / force / closed-loop protocols."""
