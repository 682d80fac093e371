"""`python -m weaksight.ops router|up|status|tap ...`"""

from weaksight.ops import main

main()
