"""In-process runs: one scenario (``runner``, what ``hil sim`` does) and many (``sweep``)."""
