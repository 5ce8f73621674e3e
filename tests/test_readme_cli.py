"""The README's CLI table says what the CLI takes: every command it lists exists, every option it
shows is one the command accepts, and every choice it spells out (`--mode lockstep|realtime`) is
one of the option's choices. Read from the README's text and the CLI's own parser, nothing run."""
import argparse
import re
from pathlib import Path

import pytest

from flexcart_tools.cli import build_parser

README = Path(__file__).resolve().parents[1] / 'README.md'


def _subcommands(parser: argparse.ArgumentParser) -> dict:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _table_rows() -> list[str]:
    section = README.read_text().split('\n## The CLI\n', 1)[1].split('\n## ', 1)[0]
    return [line.split(' | ')[0][2:].strip() for line in section.splitlines()
            if line.startswith('| `') and ('flexcart ' in line or line.startswith('| `...'))]


def _commands_of(cell: str) -> tuple[list[list[str]], str]:
    """([[verb], [verb, subverb], ...], the cell's text after the command words)."""
    text = cell.strip('`').replace('\\|', '|')
    if text.startswith('... '):                      # "... scan/robust/design [--workers N ...]"
        verbs, _, rest = text[4:].partition(' ')
        return [[v] for v in verbs.split('/')], rest
    words = text.split()
    assert words[0] == 'flexcart', cell
    command = [words[1]]
    if len(words) > 2 and re.fullmatch(r'[a-z][a-z-]*', words[2]):
        command.append(words[2])                      # "flexcart bag info BAG ..."
    return [command], ' '.join(words[1 + len(command):])


def _parser_of(command: list[str]) -> argparse.ArgumentParser:
    parser = build_parser()
    for word in command:
        subs = _subcommands(parser)
        assert word in subs, f'README lists `flexcart {" ".join(command)}`: the CLI has no {word!r}'
        parser = subs[word]
    return parser


ROWS = _table_rows()


def test_the_table_lists_the_commands_of_the_cli():
    listed = {_commands_of(cell)[0][0][0] for cell in ROWS}
    assert listed == set(_subcommands(build_parser())), 'README CLI table vs the CLI'


@pytest.mark.parametrize('cell', ROWS, ids=[c.split(' [')[0].strip('`') for c in ROWS])
def test_every_option_and_choice_the_table_shows_is_the_commands(cell):
    commands, rest = _commands_of(cell)
    for command in commands:
        parser = _parser_of(command)
        options = {s: a for a in parser._actions for s in a.option_strings}
        for option, value in re.findall(r'(--[a-z][a-z-]*)(?: ([^\s\]\[]+))?', rest):
            assert option in options, f'`flexcart {" ".join(command)}` has no {option}'
            choices = options[option].choices
            if value and '|' in value and choices is not None:
                shown = set(value.split('|'))
                assert shown <= set(choices), f'{option}: README shows {sorted(shown)}, the CLI takes {sorted(choices)}'


def test_the_common_options_paragraph_names_the_commands_that_take_them():
    section = README.read_text().split('\n## The CLI\n', 1)[1].split('\n| command |', 1)[0]
    text = ' '.join(section.split())
    claims = re.findall(r'((?:`[a-z-]+`(?:, | and )?)+)\)? takes? ((?:`--[a-z]+[^`]*`(?: \([^)]*\))?(?:, | and )?)+|the first three)', text)
    assert len(claims) >= 3, claims
    subs = _subcommands(build_parser())
    previous = None
    for commands, options in claims:
        names = re.findall(r'`([a-z-]+)`', commands)
        opts = previous[:3] if options == 'the first three' else re.findall(r'`(--[a-z]+)', options)
        previous = opts
        for name in names:
            taken = {s for a in subs[name]._actions for s in a.option_strings}
            missing = [o for o in opts if o not in taken]
            assert not missing, f'README: `flexcart {name}` takes {opts}; it has not {missing}'


def test_every_benchmark_command_in_the_readme_names_a_bench_and_options_it_has():
    """`python bench/NAME.py --option ...` anywhere in the README: the file exists and declares
    each option (read from its source: the benchmarks are not run here)."""
    root = README.parent
    commands = re.findall(r'python (bench/[a-z_]+\.py)([^`\n]*)', README.read_text())
    assert len({path for path, _ in commands}) >= 8, commands
    for path, rest in commands:
        assert (root / path).is_file(), f'README runs {path}: no such file'
        source = (root / path).read_text()
        for option in re.findall(r'(?<![\w-])(--[a-z][a-z-]*)', rest):
            assert f"'{option}'" in source, f'README: {path} {option}, which it does not declare'
