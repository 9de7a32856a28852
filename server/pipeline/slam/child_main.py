"""Entry point of the ORB-SLAM3 child process (see `child`); imported by nothing else, so
`python -m` runs it without the package having imported it first."""

from server.pipeline.slam.child import main

if __name__ == "__main__":
    main()
