# Thin wrappers around dev.py, which needs nothing but Python 3.11 and pip.
.PHONY: demo test bench lint
demo:
	python3 dev.py demo
test:
	python3 dev.py test
bench:
	python3 dev.py bench
lint:
	python3 dev.py check
