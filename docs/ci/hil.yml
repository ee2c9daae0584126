# Example GitHub Actions workflow: HIL tests of a firmware change through the mflc pytest plugin.
# Copy to .github/workflows/hil.yml in a repository that holds this project (or your fork of the firmware).
# It builds the native firmware and the STM32F405 image, then runs the HIL tests on both: natively and in QEMU
# (qemu-system-arm -M netduinoplus2), with --mflc-require so that a missing build fails instead of skipping.
name: hil
on: [push, pull_request]

jobs:
  hil:
    runs-on: ubuntu-24.04
    timeout-minutes: 30
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Toolchains (host C, arm-none-eabi, QEMU)
        run: |
          sudo apt-get update
          sudo apt-get install -y --no-install-recommends cmake ninja-build gcc clang \
            gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm
      - name: Host package with the plugin
        run: |
          python -m venv .venv
          .venv/bin/pip install -r requirements.txt
          .venv/bin/pip install --no-deps -e . pytest
      - name: Build the firmware (native + STM32F405 image)
        run: bash tools/build.sh
      - name: Lint
        run: .venv/bin/pip install ruff && .venv/bin/ruff check
      - name: HIL tests, native and QEMU
        run: .venv/bin/python -m pytest -q examples/pytest_hil --mflc-firmware native,qemu --mflc-require
