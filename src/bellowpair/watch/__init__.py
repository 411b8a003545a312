"""``bellowpair watch``: a run watched live in the browser, in a process of its own.

:mod:`.page` builds the page (the paper's Fig. 4 panels and the loop's, from the run log as
it is written); :mod:`.server` serves it on loopback (the standard library's HTTP server; the page's
script and uPlot come from the package).  The page only
reads the log: it can neither slow nor stop the loop.
"""
