"""Offline-trained base policies and the frozen interface the online methods use."""
