from prefmmt_jax.labeling.cli import main
import sys

if __name__ == "__main__":
    sys.exit(main())
