"""Human preference labelling in the browser: ``prefmmt-label prepare | serve | export``.

  prepare.py   a labelling folder: the query pairs (picked as the generated labels pick them, or
               given) and one rendered clip per segment
  render.py    offscreen MuJoCo frames of a segment from its stored simulator state, as film strips
  answers.py   the append-only answer log (atomic, locked, latest answer of an annotator wins)
  server.py    the local web page (stdlib ``http.server``) that plays two clips and records answers
  export.py    PT's three files and our npz from the answers
  summary.py   answers per annotator, Cohen's kappa, agreement with the simulated teachers
  cli.py       the ``prefmmt-label`` command
"""
