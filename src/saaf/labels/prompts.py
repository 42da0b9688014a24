"""The SaaF paper's two system prompts for the VLM (verbatim) and saaf's JSON answer format.

``PROMPT_VERSION`` names the prompts by content: labels.json and the labels stage's digest record it, so
labels asked with other prompts are never mistaken for these (and a changed prompt reruns the stage).
"""

import hashlib

LABEL_PROMPT = (
    "Please output various names that accurately expresses the characteristics of this object. If proper "
    "nouns such as product names are known, they should also be output as label names. Label names should "
    "include the shape, color, and other distinguishing characteristics. If you know this character, create "
    "some labels include the unique character name. When manufacturer's or brand's name or logo is written "
    "on the product, you have to include that in some labels. Do not focus on the blacked-out silhouettes, "
    "but only on the colored areas to generate labels."
)

AMBIGUOUS_PROMPT = (
    "Please make about 100 labels for each object. Create some labels that focuses on the super category of "
    "the object."
)

# Added by saaf (the paper does not say how it parsed GPT-4o's answer): a strict JSON schema with levels.
JSON_INSTRUCTION = (
    "Answer with strict JSON only, no prose and no code fences: "
    '{"labels": [{"text": "...", "level": "..."}]} '
    'where "level" is one of "specific" (proper names, brands, a precise description of this very object), '
    '"attribute" (colour, shape, material or other characteristics), "category" (the common name of the '
    'object class) or "supercategory" (broader classes).'
)

USER_TEXT = (
    "The image is a collage of several views of one object; everything except the object is blacked out. "
    "Generate the labels for this object."
)

PROMPT_VERSION = (
    "paper-json-"
    + hashlib.sha1(
        "\n".join((LABEL_PROMPT, AMBIGUOUS_PROMPT, JSON_INSTRUCTION, USER_TEXT)).encode()
    ).hexdigest()[:10]
)
