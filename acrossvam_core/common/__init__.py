"""Logic shared by training, evaluation, inference and the viz layer, below all of them.

``windows`` (window sets, frame tensors, persistence, trajectory error, rollouts), ``cache`` (the
particle cache), ``text_sources`` (the language controls' texts), ``metrics`` and ``lpips``. Nothing
here imports ``train``, ``eval`` or ``inference``, so none of those needs another to share a helper.
"""
