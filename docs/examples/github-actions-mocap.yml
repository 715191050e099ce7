# Copy to .github/workflows/mocap.yml: your tests against a mocapstream replay, no suit needed.
# ci_recipe.sh in mocapstream's docs/examples/ runs the same steps (its test suite runs it).
name: mocap replay tests
on: [push, pull_request]
jobs:
  test:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.12"
      - name: Install
        run: pip install mocapstream pytest
      - name: Make the capture the tests need (2 performers, 120 Hz, 3 Lost bursts each)
        run: mocapstream synth --seconds 1 --rate 120 --performers 2 --lost-bursts 3 --seed 1 --out take.mcap
      - name: Python tests (the mocap_replay fixture)
        run: python -m pytest -q tests
      - name: Any other program, against the CLI replay in the background (TCP)
        run: |
          mocapstream replay take.mcap --tcp-listen 127.0.0.1:7003 --wait-clients 1 --quiet &
          # your application connects here; mocapstream listen stands in for it
          mocapstream listen --tcp 127.0.0.1:7003 --frames 240 --json > received.json
          wait $!  # the replay's exit status: 0 once every frame is sent
